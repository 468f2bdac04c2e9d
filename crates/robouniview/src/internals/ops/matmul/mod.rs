//! y = act(x w + b) (+ y): the one matmul every Linear layer runs through.
//!
//! Weights are stored transposed, `[K, N]` (nn.Linear keeps `[N, K]`), so that consecutive output
//! columns are consecutive in memory and a thread can load them as vec4.
//!
//! Weights are stored as f32 or, optionally, f16 ([`WeightStorage`]): half the memory and half
//! the weight traffic. Uploaded weights are laid out in 64-column panels (see [`f32_panels`],
//! [`f16_panels`]), in a buffer, a texture or both ([`Placement`]): the columns a workgroup of
//! the tiled kernels computes are then one contiguous stream. Weights that other kernels write
//! (cosFormer's per-head kv) stay `[K, N]` f32 rows ([`Linear::rows`]). Every kernel has a variant per layout (`matmul_*`,
//! `matmul_*_panels`, `matmul_*_f16`, the `W` define of `shaders/matmul_*.wgsl`); the f16 ones
//! widen the halves with `unpack2x16float` (core WGSL, so no adapter feature is needed): x,
//! bias, y and the accumulation stay f32.

pub use super::params::Activation;
use super::params::{MatmulParams, MATMUL_ACCUMULATE, MATMUL_HAS_BIAS, TEXTURE_WIDTH};
use crate::error::{Error, Result};
use crate::gpu::kernels::{self, Kernel};
use crate::gpu::{AdapterKind, Binding, GpuContext, GpuTensor, KernelTier, PlanBuilder};

// One module per kernel: what it supports and how it dispatches. A new kernel is a template
// whose variants declare `FAMILY=<name>` (build.rs then finds it by key), a [`Family`] arm, and
// a module here.
mod cpu_gemv;
mod cpu_tiles;
mod gpu_coop;
mod gpu_coop16;
mod gpu_gemv;
mod gpu_tiles;
mod gpu_tiles64;
mod naive;

/// Which matmul kernel: chosen by the context's [`KernelTier`] unless forced. A forced kernel
/// that cannot run a product (its feature missing, a layout it does not read) falls back to the
/// next one down, as the notes on each say; none fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulVariant {
    /// One output per invocation: the reference kernel.
    Naive,
    /// The CPU family (lavapipe): [`Self::CpuGemv`] for products of at most
    /// [`GEMV_MAX_ROWS`] rows, [`Self::CpuTilesXTexture`] (else [`Self::CpuTiles`]) for taller
    /// ones.
    Cpu,
    /// Register tiles, no workgroup memory, no barriers (`matmul_cpu.wgsl`, 8 columns per lane).
    /// Needs 64-bit integers, subgroups of 8 or more and, for `[K, N]` row weights, N % 8 == 0;
    /// other products run `Gpu`.
    CpuTiles,
    /// [`Self::CpuTiles`] reading x from a texture that a copy fills just before the dispatch
    /// (`matmul_cpu*_xtex`: two texel loads per 8 values cost less than one storage load). For
    /// f16 weights and weights in textures, x starting and striding on 8-float boundaries and
    /// fitting one texture, on an adapter with read-only rgba32float storage textures; otherwise
    /// `CpuTiles`. What the family runs for taller products where it can.
    CpuTilesXTexture,
    /// Every weight read once for up to 32 rows (`matmul_cpu_gemv*`, 16 columns per lane); taller
    /// products run in blocks of 32 rows. Same requirements as `CpuTiles`.
    CpuGemv,
    /// The GPU family, as the context's tier picks (on a CPU-tier context, as the `gpu` tier):
    /// [`Self::GpuGemv`] for at most [`GEMV_MAX_ROWS`] rows, then [`Self::GpuCoop`] (tier
    /// `gpu-coop`: [`Self::GpuCoop16`] where the adapter lists that shape),
    /// [`Self::GpuTilesF16`] (tiers `gpu-f16` and up, f16 weights) or [`Self::GpuTiles`].
    Gpu,
    /// 64x64 workgroup-memory tiles (`matmul_gpu.wgsl`): any shape, offset, stride and layout; the
    /// fallback of every other kernel.
    GpuTiles64,
    /// 128x128 tiles, 8x8 per invocation, double-buffered K (`matmul_gpu_tiles.wgsl`), f32
    /// operands. Panel weights; `[K, N]` rows run `GpuTiles64`.
    GpuTiles,
    /// `GpuTiles` with f16 operands (f32 sums) for f16 weights; needs SHADER_F16. Otherwise
    /// `GpuTiles`.
    GpuTilesF16,
    /// One subgroup per 4 columns, lanes splitting K, `subgroupAdd` (`matmul_gpu_gemv.wgsl`);
    /// taller products in blocks of 32 rows. Needs subgroups; otherwise `GpuTiles`.
    GpuGemv,
    /// Cooperative matrices in the adapter's shape: [`Self::GpuCoop16`] where it lists
    /// 16x16x16 f16 ones, else 8x8 f32 matrices (`matmul_gpu_coop.wgsl`, unproven): panel
    /// weights and an adapter with 8x8x8 f32 cooperative matrices; otherwise `GpuTilesF16`.
    GpuCoop,
    /// Cooperative 16x16x16 matrices, f16 operands (f32 weights rounded too) and f32 sums
    /// (`matmul_gpu_coop16.wgsl`, unproven). Panel weights, SHADER_F16 and an adapter listing
    /// that shape; otherwise as `GpuCoop` without it.
    GpuCoop16,
}

/// Products of at most this many rows run the row-vector kernel on the CPU family.
pub const GEMV_MAX_ROWS: usize = 32;

/// A matmul kernel's key: build.rs generates [`kernels::matmul_kernel`], which maps a key to the
/// variant of the `shaders/matmul_*.wgsl` templates declared with the same `FAMILY`, `W`, `XT`,
/// `LSTM` and `MAX_ROWS` defines, so code selects kernels by what they do, not by constant name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MatmulKey {
    pub family: Family,
    /// How the kernel reads the weight.
    pub weights: WeightLayout,
    /// x read through a texture (the CPU tiles' `_xtex` variants).
    pub x_texture: bool,
    /// The LSTM cell step in the epilogue (`matmul_lstm`).
    pub lstm: bool,
    /// How many rows the text is unrolled for (the CPU kernels; the others ignore it).
    pub rows: RowClass,
}

/// The kernels (a template's `FAMILY` define, in snake case).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Family {
    /// `matmul_naive.wgsl`: one output per invocation.
    Naive,
    /// `matmul_cpu.wgsl`, 8 columns per lane, up to 32 rows a workgroup (`cpu_tiles`).
    CpuTiles,
    /// `matmul_cpu.wgsl`, 16 columns per lane: the row-vector shape (`cpu_gemv`).
    CpuGemv,
    /// `matmul_gpu.wgsl`: 64x64 workgroup-memory tiles, any layout (`gpu_tiles64`).
    GpuTiles64,
    /// `matmul_gpu_tiles.wgsl`, f32 operands (`gpu_tiles`).
    GpuTiles,
    /// `matmul_gpu_tiles.wgsl`, f16 operands (`gpu_tiles`).
    GpuTilesF16,
    /// `matmul_gpu_gemv.wgsl`: subgroup row vectors (`gpu_gemv`).
    GpuGemv,
    /// `matmul_gpu_coop.wgsl`: 8x8 f32 cooperative matrices (`gpu_coop`).
    GpuCoop,
    /// `matmul_gpu_coop16.wgsl`: 16x16x16 cooperative matrices, f16 operands, f32 sums
    /// (`gpu_coop16`).
    GpuCoop16,
}

/// How a kernel reads a weight: the `W` define of the matmul templates (0-4 in this order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightLayout {
    /// f32 `[K, N]` rows in a buffer (weights other kernels write).
    F32Rows,
    /// f32 in 64-column panels in a buffer ([`f32_panels`]).
    F32Panels,
    /// f16 in 64-column panels in a buffer ([`f16_panels`]).
    F16Panels,
    /// The f32 panels' bytes in an rgba32float texture (CPU kernels).
    F32Texture,
    /// The f16 panels' bytes in an rgba32uint texture (CPU kernels).
    F16Texture,
}

/// How many rows a CPU kernel's text is unrolled for (its `MAX_ROWS`): the smallest that holds
/// a dispatch's ROWS. Compile time follows the text's size, so short blocks get short texts
/// (`shaders/matmul_cpu.wgsl`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowClass {
    Rows8,
    Rows16,
    Rows32,
}

impl RowClass {
    /// The class of a workgroup of `rows` rows (at most 32).
    pub fn holding(rows: usize) -> Self {
        match rows {
            0..=8 => Self::Rows8,
            9..=16 => Self::Rows16,
            _ => Self::Rows32,
        }
    }
}

impl MatmulVariant {
    pub fn for_kind(kind: AdapterKind) -> Self {
        match kind {
            AdapterKind::Cpu => Self::Cpu,
            AdapterKind::Gpu => Self::Gpu,
        }
    }

    pub fn for_tier(tier: KernelTier) -> Self {
        Self::for_kind(tier.kind())
    }
}

/// The precision matmul weights are stored in on the device (`PolicyOptions::weight_storage`).
/// How they are laid out (64-column panels, in a buffer, a texture or both) is the runtime's
/// choice per adapter ([`Placement`]), not the user's.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightStorage {
    /// One f32 per weight.
    #[default]
    F32,
    /// Rounded to f16 (round to nearest even), two per u32: half the memory and traffic. The
    /// kernels widen each half to f32 and accumulate in f32.
    F16,
}

/// Where [`Linear::upload`] holds a weight's panels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Placement {
    /// A storage buffer, which every kernel reads.
    Buffer,
    /// A buffer and the same bytes in a read-only storage texture, which the CPU kernels read
    /// instead (on lavapipe a texel load costs about half a storage load with a computed offset:
    /// docs/kernels.md, "Weights through textures"); twice the memory. Tests and benchmarks.
    BufferAndTexture,
    /// The texture alone, no buffer: what every weight is loaded as on the `cpu` tier (see
    /// [`placement_for`]), where every product runs a CPU kernel. A product that resolves to
    /// another kernel (a forced variant) is an error.
    TextureOnly,
}

impl WeightLayout {
    /// Bytes of a `[K, N]` weight in this layout (panels: N padded to a multiple of 64).
    pub fn bytes(self, k: usize, n: usize) -> usize {
        match self {
            Self::F32Rows => k * n * 4,
            Self::F16Panels | Self::F16Texture => k * n.next_multiple_of(PANEL) * 2,
            Self::F32Panels | Self::F32Texture => k * n.next_multiple_of(PANEL) * 4,
        }
    }

    pub fn is_f16(self) -> bool {
        matches!(self, Self::F16Panels | Self::F16Texture)
    }
}

/// A linear layer on the GPU: a `[K, N]` weight, `bias` `[N]` (always f32). The weight is held in
/// a buffer, a texture or both, each with its layout ([`WeightLayout`]: `[K, N]` f32 rows for
/// weights other kernels write, else 64-column panels, read by the matmul kernels only).
#[derive(Clone, Debug)]
pub struct Linear {
    pub k: usize,
    pub n: usize,
    /// The weight in a buffer: f32 rows, f32 panels or f16 panels.
    pub buffer: Option<(wgpu::Buffer, WeightLayout)>,
    /// The panels' bytes in a texture: f32 or f16 texture.
    pub texture: Option<(wgpu::TextureView, WeightLayout)>,
    pub bias: Option<GpuTensor>,
}

impl Linear {
    pub fn k(&self) -> usize {
        self.k
    }
    pub fn n(&self) -> usize {
        self.n
    }

    /// The precision it is held in.
    pub fn storage(&self) -> WeightStorage {
        let layout = self.buffer.as_ref().map(|b| b.1).or(self.texture.as_ref().map(|t| t.1));
        if layout.is_some_and(WeightLayout::is_f16) {
            WeightStorage::F16
        } else {
            WeightStorage::F32
        }
    }

    /// Where it is held.
    pub fn placement(&self) -> Placement {
        match (&self.buffer, &self.texture) {
            (Some(_), Some(_)) => Placement::BufferAndTexture,
            (None, Some(_)) => Placement::TextureOnly,
            _ => Placement::Buffer,
        }
    }

    /// The layout of its buffer, if it has one.
    pub fn buffer_layout(&self) -> Option<WeightLayout> {
        self.buffer.as_ref().map(|b| b.1)
    }

    /// Whether its buffer holds panels (every kernel but the CPU ones and `matmul_gpu` needs them).
    pub fn has_panels(&self) -> bool {
        matches!(self.buffer_layout(), Some(WeightLayout::F32Panels | WeightLayout::F16Panels))
    }

    /// A `[K, N]` f32 tensor as it is (rows: weights that other kernels write).
    pub fn rows(w_t: GpuTensor, bias: Option<GpuTensor>) -> Result<Self> {
        let &[k, n] = w_t.shape.as_slice() else {
            return Err(Error::shape("linear", format!("a weight is [K, N], not {:?}", w_t.shape)));
        };
        Ok(Self { k, n, buffer: Some((w_t.buffer, WeightLayout::F32Rows)), texture: None, bias })
    }

    /// Upload a `[K, N]` (already transposed) f32 weight in 64-column panels, in `storage`'s
    /// precision (f16: rounded to nearest even by `half`'s `f16::from_f32`), held as `placement`
    /// says; a weight too large for one texture is held in a buffer alone.
    #[allow(clippy::too_many_arguments)]
    pub fn upload(
        ctx: &GpuContext,
        label: &str,
        k: usize,
        n: usize,
        w_t: &[f32],
        bias: Option<GpuTensor>,
        storage: WeightStorage,
        placement: Placement,
    ) -> Result<Self> {
        Self::upload_values(ctx, label, k, n, WeightValues::Transposed(w_t), bias, storage, placement)
    }

    /// [`Linear::upload`] of values in either layout ([`WeightValues`]): the panels are written
    /// straight into the upload's staging memory where the weight goes to a texture alone or to a
    /// buffer (no host copy of the weight on the way), on several threads for large weights.
    #[allow(clippy::too_many_arguments)]
    pub fn upload_values(
        ctx: &GpuContext,
        label: &str,
        k: usize,
        n: usize,
        values: WeightValues,
        bias: Option<GpuTensor>,
        storage: WeightStorage,
        placement: Placement,
    ) -> Result<Self> {
        values.check(label, k, n)?;
        let (buffer, texture) = match storage {
            WeightStorage::F32 => {
                let layouts = (WeightLayout::F32Panels, WeightLayout::F32Texture);
                place(ctx, label, k, n, values, |v| v, wgpu::TextureFormat::Rgba32Float, placement, layouts)?
            }
            WeightStorage::F16 => {
                let layouts = (WeightLayout::F16Panels, WeightLayout::F16Texture);
                let half = |v: f32| half::f16::from_f32(v).to_bits();
                place(ctx, label, k, n, values, half, wgpu::TextureFormat::Rgba32Uint, placement, layouts)?
            }
        };
        Ok(Self { k, n, buffer, texture, bias })
    }
}

/// A Linear weight's f32 values on the host, in one of two layouts.
#[derive(Clone, Copy, Debug)]
pub enum WeightValues<'a> {
    /// `[K, N]` row-major (already transposed).
    Transposed(&'a [f32]),
    /// nn.Linear's `[N, K]` as a file holds it, each value times `scale` (a gate folded in at
    /// load; 1: as stored), output column `groups * u + q` taken from row `q * (N / groups) + u`
    /// (gate blocks interleaved, `model::loader::LinearParts`; 1: rows in order).
    Rows { values: &'a [f32], scale: f32, groups: usize },
}

impl WeightValues<'_> {
    fn check(&self, label: &str, k: usize, n: usize) -> Result<()> {
        let bad = |message: String| Err(Error::BadInput { what: format!("linear weight {label}"), message });
        let (Self::Transposed(v) | Self::Rows { values: v, .. }) = self;
        if Some(v.len()) != k.checked_mul(n) {
            return bad(format!("{} values for [{k}, {n}]", v.len()));
        }
        if let Self::Rows { groups, .. } = self {
            if *groups == 0 || !n.is_multiple_of(*groups) {
                return bad(format!("{n} outputs do not split into {groups} gate blocks"));
            }
        }
        Ok(())
    }
}

/// Where [`fill_panels`] writes: a host slice or mapped staging memory, which is written and never
/// read (mapped memory may be write-combining), by several threads at once, each at its own
/// panels' indices.
struct Sink<'a, T> {
    ptr: std::ptr::NonNull<T>,
    len: usize,
    _to: std::marker::PhantomData<&'a mut [T]>,
}

// SAFETY: a `Sink` is a `&mut [T]` that threads write at disjoint indices (`fill_panels` gives each
// thread whole panels of its own); it never reads.
unsafe impl<T: Send> Send for Sink<'_, T> {}
unsafe impl<T: Send> Sync for Sink<'_, T> {}

impl<'a, T: bytemuck::Pod> Sink<'a, T> {
    fn slice(out: &'a mut [T]) -> Self {
        Self { len: out.len(), ptr: std::ptr::NonNull::from(out).cast(), _to: std::marker::PhantomData }
    }

    /// Mapped bytes as values of `T`; `None` where they are not aligned for `T`.
    fn mapped(mut bytes: wgpu::WriteOnly<'a, [u8]>) -> Option<Self> {
        let ptr = bytes.as_raw_element_ptr();
        let aligned = (ptr.as_ptr() as usize).is_multiple_of(std::mem::align_of::<T>());
        aligned.then(|| Self { len: bytes.len() / std::mem::size_of::<T>(), ptr: ptr.cast(), _to: std::marker::PhantomData })
    }

    /// Value `i` is `v` (an index past the end is dropped: never reached by `fill_panels`).
    #[inline]
    fn put(&self, i: usize, v: T) {
        if i < self.len {
            // SAFETY: in bounds, valid for writes for 'a, and no other thread writes index i.
            unsafe { self.ptr.as_ptr().add(i).write(v) }
        }
    }
}

/// Write the `[K, N]` weight `values` as 64-column panels (the layout of [`f32_panels`]; `K * N`
/// rounded up to 64 columns values), each value converted by `f`, padding columns zero. In
/// blocks of 64 k rows by a panel's 64 columns (16 KiB of output, the inputs' 64 row pieces:
/// both in L1 whichever way the source runs), and for weights of 2^20 values or more on the
/// load's threads (`gpu::compile_threads`), a share of the panels each.
fn fill_panels<T: bytemuck::Pod + Default + Send>(out: &Sink<T>, values: WeightValues, k: usize, n: usize, f: impl Fn(f32) -> T + Sync) {
    const RB: usize = 64;
    let per_panel = k * PANEL;
    let count = n.div_ceil(PANEL);
    let fill = |p: usize| {
        let base = p * per_panel;
        for r0 in (0..k).step_by(RB) {
            let r1 = (r0 + RB).min(k);
            for j in 0..PANEL {
                let c = p * PANEL + j;
                let dst = (r0..r1).map(|r| base + r * PANEL + j);
                match values {
                    _ if c >= n => dst.for_each(|i| out.put(i, T::default())),
                    WeightValues::Transposed(w) => dst.zip(r0..r1).for_each(|(i, r)| out.put(i, f(w[r * n + c]))),
                    WeightValues::Rows { values, scale, groups } => {
                        let per = n / groups;
                        let row = (c % groups) * per + c / groups;
                        let src = &values[row * k + r0..row * k + r1];
                        if scale == 1.0 {
                            dst.zip(src).for_each(|(i, &v)| out.put(i, f(v)));
                        } else {
                            dst.zip(src).for_each(|(i, &v)| out.put(i, f(v * scale)));
                        }
                    }
                }
            }
        }
    };
    let threads = if per_panel * count >= 1 << 20 { crate::gpu::compile_threads() } else { 1 };
    if threads <= 1 {
        (0..count).for_each(fill);
        return;
    }
    let share = count.div_ceil(threads);
    std::thread::scope(|s| {
        for first in (0..count).step_by(share) {
            let fill = &fill;
            s.spawn(move || (first..(first + share).min(count)).for_each(fill));
        }
    });
}

/// The panels of a weight held as `placement` says, written into the staging memory of each
/// upload (a texture's, a buffer's, or both: a second pass); a weight too large for one texture
/// is held in a buffer alone.
#[allow(clippy::too_many_arguments)]
fn place<T: bytemuck::Pod + Default + Send>(
    ctx: &GpuContext,
    label: &str,
    k: usize,
    n: usize,
    values: WeightValues,
    f: impl Fn(f32) -> T + Sync,
    format: wgpu::TextureFormat,
    placement: Placement,
    layouts: (WeightLayout, WeightLayout),
) -> Result<Held> {
    let len = k * n.next_multiple_of(PANEL);
    let (width, height) = texture_size::<T>(len);
    let max = ctx.limits.max_texture_dimension_2d as usize;
    let texture = match placement {
        Placement::TextureOnly | Placement::BufferAndTexture if width <= max && height <= max => {
            let texture = ctx.create_texture(label, width as u32, height as u32, format)?;
            ctx.upload_texture_with(label, &texture, TEXTURE_WIDTH * 16, height as u32, |view| write_mapped(view, len, values, k, n, &f))?;
            Some((texture.create_view(&wgpu::TextureViewDescriptor::default()), layouts.1))
        }
        _ => None,
    };
    let buffer = if texture.is_some() && placement == Placement::TextureOnly {
        None
    } else {
        let bytes = (len * std::mem::size_of::<T>()) as u64;
        Some((ctx.upload_with(label, bytes, |view| write_mapped(view, len, values, k, n, &f))?, layouts.0))
    };
    Ok((buffer, texture))
}

/// A texture of [`TEXTURE_WIDTH`] texels a row (16 bytes each) holding `len` values of `T`.
fn texture_size<T>(len: usize) -> (usize, usize) {
    let per_texel = 16 / std::mem::size_of::<T>();
    let width = TEXTURE_WIDTH as usize;
    (width, len.div_ceil(per_texel * width).max(1))
}

/// The panels into mapped staging bytes, their first `len` values, the rest of `bytes` zero
/// (staging memory is reused). Staging memory is aligned for `T` in practice; where it is not,
/// the panels go through a host copy.
fn write_mapped<T: bytemuck::Pod + Default + Send>(
    mut bytes: wgpu::WriteOnly<[u8]>,
    len: usize,
    values: WeightValues,
    k: usize,
    n: usize,
    f: &(impl Fn(f32) -> T + Sync),
) {
    let end = (len * std::mem::size_of::<T>()).min(bytes.len());
    let (mut head, mut tail) = bytes.slice(..).split_at(end);
    tail.fill(0);
    match Sink::<T>::mapped(head.slice(..)) {
        Some(out) => fill_panels(&out, values, k, n, f),
        None => {
            let mut panels = vec![T::default(); len];
            fill_panels(&Sink::slice(&mut panels), values, k, n, f);
            let panels: &[u8] = bytemuck::cast_slice(&panels);
            head.copy_from_slice(&panels[..end]);
        }
    }
}

type Held = (Option<(wgpu::Buffer, WeightLayout)>, Option<(wgpu::TextureView, WeightLayout)>);

/// Whether `ctx` can hold weights as textures alone ([`Placement::TextureOnly`]): the `cpu` tier,
/// whose kernels are the ones that read them, on an adapter where they run (64-bit integers,
/// subgroups of 8 or more, as `cpu_tiles::supports` asks) and that offers read-only storage
/// textures of rgba32float and rgba32uint. On that tier every product resolves to a CPU kernel:
/// the family's choice, and storage buffers end on 32-byte boundaries
/// (`GpuContext::check_buffer_size`), so `cpu_tiles::supports` holds for every x view.
pub fn texture_only_supported(ctx: &GpuContext) -> bool {
    ctx.tier == KernelTier::Cpu
        && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Float)
        && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Uint)
        && cpu_kernels_run_on(ctx)
}

/// Where a loaded weight is held on `ctx`: where [`texture_only_supported`], every product runs a
/// CPU kernel, and those read weights from a texture faster than from a buffer, so weights are
/// held as the texture alone (f32: docs/kernels.md, "Weights through textures"; f16: one
/// rgba32uint texel holds a lane's 8 halves, one load where f32 takes two, "f16 weights as
/// textures by default"); elsewhere in a buffer. The model loader and `bench --matmul` both go
/// through here.
pub fn placement_for(ctx: &GpuContext) -> Placement {
    if texture_only_supported(ctx) {
        Placement::TextureOnly
    } else {
        Placement::Buffer
    }
}

/// Width of the column panels of uploaded weights: the tile width of the `matmul_cpu` and
/// `matmul_gpu` kernels, half that of `matmul_cpu_gemv`.
pub const PANEL: usize = 64;

/// A `[K, N]` matrix in 64-column panels, panel after panel, each K rows of 64 values: element
/// (k, n) is value `((n / 64) * K + k) * 64 + n % 64`, N padded with zero columns to a multiple
/// of 64, each value converted by `f`.
fn panels<T: bytemuck::Pod + Default + Send>(w_t: &[f32], k: usize, n: usize, f: impl Fn(f32) -> T + Sync) -> Vec<T> {
    let mut out = vec![T::default(); k * n.next_multiple_of(PANEL)];
    if w_t.len() == k * n {
        fill_panels(&Sink::slice(&mut out), WeightValues::Transposed(w_t), k, n, f);
    }
    out
}

/// A `[K, N]` f32 matrix as the f16 weight layout: each half the f32 rounded to nearest even
/// (IEEE binary16, overflow to infinity), in panels of 64 columns, panel after panel, each K rows
/// of 64 halves: element (k, n) is half `((n / 64) * K + k) * 64 + n % 64`. N is padded with zero
/// columns to a multiple of 64. Two halves per u32 on the GPU (little-endian: the lower column in
/// the low 16 bits).
///
/// Why panels: a workgroup of the tiled kernels computes 64 or 128 columns, and with panels it
/// reads its weights as sequential streams. On lavapipe the `[K, N]` row layout (128 bytes per k
/// row of a tile, 2N bytes apart) made the f16 CPU kernel 0.55-0.7x as fast as the f32 one for
/// weights of 4 MB and more although it moves half the bytes; panels make it 1.15-1.6x as fast on
/// the ViT shapes and 1.9-4.5x at M = 12 (see `shaders/matmul_cpu.wgsl`).
pub fn f16_panels(w_t: &[f32], k: usize, n: usize) -> Vec<u16> {
    panels(w_t, k, n, |v| half::f16::from_f32(v).to_bits())
}

/// A `[K, N]` f32 matrix in the same 64-column panels as [`f16_panels`], as f32: the layout of
/// uploaded f32 weights. With `[K, N]` rows the row-vector kernel ran 2.7x slower on the
/// decoder's shapes (10x2048x8192, lavapipe), the access pattern again.
pub fn f32_panels(w_t: &[f32], k: usize, n: usize) -> Vec<f32> {
    panels(w_t, k, n, |v| v)
}

/// Rows of a matrix inside a buffer: row r starts at `offset + r * ld` (in f32 elements).
#[derive(Clone, Copy, Debug)]
pub struct MatView<'a> {
    pub t: &'a GpuTensor,
    pub offset: usize,
    pub ld: usize,
}

impl GpuTensor {
    /// The tensor as a dense row-major matrix [rows, last dim].
    pub fn mat(&self) -> MatView<'_> {
        MatView { t: self, offset: 0, ld: self.cols() }
    }
}

fn check_view(what: &str, v: &MatView, rows: usize, cols: usize) -> Result<()> {
    let need = if rows == 0 { 0 } else { v.offset + (rows - 1) * v.ld + cols };
    if v.ld < cols || need > v.t.numel() {
        return Err(Error::shape(
            "matmul",
            format!("{what}: {rows}x{cols} at offset {} stride {} exceeds tensor {:?}", v.offset, v.ld, v.t.shape),
        ));
    }
    Ok(())
}

/// Record `y[0..m] = act(x[0..m] w + b)` (`accumulate`: `y += ...`, a fused residual add).
pub fn matmul(plan: &mut PlanBuilder, x: MatView, m: usize, lin: &Linear, y: MatView, act: Activation, accumulate: bool) -> Result<()> {
    let v = MatmulVariant::for_tier(plan.ctx().tier);
    matmul_with(plan, v, x, m, lin, y, act, accumulate)
}

#[allow(clippy::too_many_arguments)]
pub fn matmul_with(
    plan: &mut PlanBuilder,
    variant: MatmulVariant,
    x: MatView,
    m: usize,
    lin: &Linear,
    y: MatView,
    act: Activation,
    accumulate: bool,
) -> Result<()> {
    record(plan, variant, x, m, lin, y, act, accumulate, None)
}

/// The LSTM cell that [`matmul_lstm`] steps after its product.
#[derive(Clone, Copy, Debug)]
pub struct LstmCell<'a> {
    /// `[hidden]`: the cell state, read and updated in place.
    pub c: &'a GpuTensor,
    /// The output h: `hidden` values from `h_offset`.
    pub h: &'a GpuTensor,
    pub h_offset: usize,
}

/// Record one LSTM position after the first: `gates += h_prev W_hh` (one row; `gates` already
/// holds `W_ih x + b`), then the cell step into `cell` (as `ops::lstm_cell`, from the stored
/// c). `w_hh`'s columns, like the gates row, hold the gates interleaved: column 4 u + q is gate q
/// (i, f, g, o) of unit u (`LinearParts::interleave_gates` at load). Where a row-vector kernel
/// takes the product (the CPU family's, or the GPU one with subgroups; weights in panels or
/// textures), the step runs in its epilogue: one dispatch instead of two per position (44 of the
/// paper LSTM's 117). Otherwise the product and `lstm_cell`, with the same result.
pub fn matmul_lstm(plan: &mut PlanBuilder, h_prev: MatView, w_hh: &Linear, gates: MatView, cell: LstmCell) -> Result<()> {
    let v = MatmulVariant::for_tier(plan.ctx().tier);
    matmul_lstm_with(plan, v, h_prev, w_hh, gates, cell)
}

/// [`matmul_lstm`] with the kernel forced (tests and benchmarks); a variant that cannot fuse runs
/// the product and `lstm_cell`.
pub fn matmul_lstm_with(
    plan: &mut PlanBuilder,
    variant: MatmulVariant,
    h_prev: MatView,
    w_hh: &Linear,
    gates: MatView,
    cell: LstmCell,
) -> Result<()> {
    let hidden = cell.c.numel();
    let h_end = cell.h_offset.checked_add(hidden);
    if w_hh.n() != 4 * hidden || w_hh.k() != hidden || h_end.is_none_or(|e| e > cell.h.numel()) {
        return Err(Error::shape(
            "matmul_lstm",
            format!(
                "W_hh {}x{} for a cell of {hidden} (c {:?}), h {:?} from {}",
                w_hh.k(),
                w_hh.n(),
                cell.c.shape,
                cell.h.shape,
                cell.h_offset
            ),
        ));
    }
    record(plan, variant, h_prev, 1, w_hh, gates, Activation::None, true, Some(cell))
}

/// [`matmul_with`], and with `lstm` ([`matmul_lstm_with`]: one accumulated row) the cell step
/// after the product: in the kernel's `LSTM` variant where its key has one
/// ([`kernels::matmul_kernel`]), else the product and `lstm_cell`.
#[allow(clippy::too_many_arguments)]
fn record(
    plan: &mut PlanBuilder,
    variant: MatmulVariant,
    x: MatView,
    m: usize,
    lin: &Linear,
    y: MatView,
    act: Activation,
    accumulate: bool,
    lstm: Option<LstmCell>,
) -> Result<()> {
    let (k, n) = (lin.k(), lin.n());
    if lstm.is_some() && (m != 1 || act != Activation::None || !accumulate) {
        return Err(Error::shape("matmul_lstm", format!("a fused cell needs one accumulated row, not {m} rows with {act:?}")));
    }
    check_view("input", &x, m, k)?;
    check_view("output", &y, m, n)?;
    if let Some(b) = &lin.bias {
        if b.numel() != n {
            return Err(Error::shape("matmul", format!("bias has {} values for {n} outputs", b.numel())));
        }
    }
    let ctx = plan.ctx();
    let flags = act as u32 | if lin.bias.is_some() { MATMUL_HAS_BIAS } else { 0 } | if accumulate { MATMUL_ACCUMULATE } else { 0 };
    let params = MatmulParams {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        flags,
        x_offset: x.offset as u32,
        ldx: x.ld as u32,
        y_offset: y.offset as u32,
        ldy: y.ld as u32,
        h_offset: lstm.map_or(0, |c| c.h_offset as u32),
    };
    if m == 0 || n == 0 {
        return Ok(());
    }
    // The CPU family's own choice runs small products in 8-row blocks (`cpu_tiles::SMALL_WEIGHTS`);
    // a forced CPU kernel runs its exact row blocks (the kernel tests reach every row class so).
    // Those run on the tiles kernel whatever their rows (not the row-vector kernel, not x through
    // a texture, an LSTM's cell in its own dispatch after the product), so a model's small
    // products need one pipeline per weight layout (LLVM's first-dispatch compile on lavapipe:
    // 0.2-0.4 s each for these, 0.5-0.8 s per row-vector one; docs/cold-start.md).
    let eight_row_blocks = variant == MatmulVariant::Cpu && k * n <= cpu_tiles::SMALL_WEIGHTS;
    let asked = variant;
    let variant = if eight_row_blocks { MatmulVariant::CpuTiles } else { variant };
    let variant = resolve(ctx, variant, &x, m, lin);
    if let Some(cell) = lstm {
        if kernels::matmul_kernel(key(variant, lin, true, RowClass::Rows8)).is_none() {
            // No LSTM variant for this kernel and weight layout: the product, then the cell.
            record(plan, asked, x, m, lin, y, act, accumulate, None)?;
            return super::lstm_cell(plan, y.t, y.offset, cell.c, cell.h, cell.h_offset, false);
        }
    }
    if let Some((buffer, layout)) = &lin.buffer {
        let need = layout.bytes(k, n) as u64;
        if buffer.size() < need {
            return Err(Error::shape(
                "matmul",
                format!("weight [{k}, {n}] in {layout:?} needs {need} bytes, its buffer has {}", buffer.size()),
            ));
        }
    }
    let bias = lin.bias.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    // A weight held as a texture alone binds it in place of the placeholder (the CPU kernels).
    let w = lin.buffer.as_ref().map(|b| &b.0).unwrap_or(ctx.dummy());
    let mut bindings: Vec<Binding> = [&x.t.buffer, w, bias, &y.t.buffer].iter().map(|b| Binding::Buffer((*b).clone())).collect();
    if let Some(c) = &lstm {
        bindings.extend([Binding::Buffer(c.c.buffer.clone()), Binding::Buffer(c.h.buffer.clone())]);
    }
    let cpu_variant = matches!(variant, MatmulVariant::CpuTiles | MatmulVariant::CpuTilesXTexture | MatmulVariant::CpuGemv);
    if lin.buffer.is_none() && !cpu_variant {
        return Err(Error::shape(
            "matmul",
            format!(
                "weight [{k}, {n}] is stored only as a texture, which only the CPU kernels read, but this {m}-row product resolves to {variant:?}"
            ),
        ));
    }
    let product = Product { x, m, lin, params, bindings, eight_row_blocks };
    let key = key(variant, lin, lstm.is_some(), RowClass::Rows32);
    match key.family {
        Family::Naive => naive::record(plan, product, key),
        Family::CpuTiles => cpu_tiles::record(plan, product, key),
        Family::CpuGemv => cpu_gemv::record(plan, product, key),
        Family::GpuTiles64 => gpu_tiles64::record(plan, product, key),
        Family::GpuTiles | Family::GpuTilesF16 => gpu_tiles::record(plan, product, key),
        Family::GpuGemv => gpu_gemv::record(plan, product, key),
        Family::GpuCoop => gpu_coop::record(plan, product, key),
        Family::GpuCoop16 => gpu_coop16::record(plan, product, key),
    }
}

/// A product after its checks: what a kernel module records.
struct Product<'a> {
    x: MatView<'a>,
    m: usize,
    lin: &'a Linear,
    params: MatmulParams,
    /// x, w, bias, y (and the LSTM's c and h): buffers, which a kernel may swap for textures.
    bindings: Vec<Binding>,
    /// The CPU kernels: every block 8 rows with the 8-row text (`cpu_tiles::SMALL_WEIGHTS`).
    eight_row_blocks: bool,
}

/// The kernel of a resolved variant for `lin` (`rows`: the CPU kernels' row class; the others
/// have one text for every row count).
fn key(variant: MatmulVariant, lin: &Linear, lstm: bool, rows: RowClass) -> MatmulKey {
    use MatmulVariant as V;
    let family = match variant {
        V::Naive => Family::Naive,
        V::CpuTiles | V::CpuTilesXTexture => Family::CpuTiles,
        V::CpuGemv => Family::CpuGemv,
        V::GpuTiles => Family::GpuTiles,
        V::GpuTilesF16 => Family::GpuTilesF16,
        V::GpuGemv => Family::GpuGemv,
        V::GpuCoop => Family::GpuCoop,
        V::GpuCoop16 => Family::GpuCoop16,
        V::Cpu | V::Gpu | V::GpuTiles64 => Family::GpuTiles64,
    };
    // The CPU kernels read the weight's texture where it has one; every other kernel its buffer.
    let cpu = matches!(family, Family::CpuTiles | Family::CpuGemv);
    let weights = match (&lin.texture, &lin.buffer) {
        (Some((_, layout)), _) if cpu => *layout,
        (_, Some((_, layout))) => *layout,
        // Only a texture, and not a CPU kernel: `record` reports it.
        (Some((_, layout)), None) => *layout,
        (None, None) => WeightLayout::F32Rows,
    };
    MatmulKey { family, weights, x_texture: variant == V::CpuTilesXTexture, lstm, rows }
}

/// The compiled kernel of `key`, with override constants.
fn kernel(ctx: &GpuContext, key: MatmulKey, constants: &[(&str, f64)]) -> Result<Kernel<MatmulParams>> {
    let source = kernels::matmul_kernel(key).ok_or_else(|| Error::shape("matmul", format!("no matmul kernel for {key:?}")))?;
    ctx.kernel(source, constants)
}

/// The kernel that runs a product: a family (`Cpu`, `Gpu`) resolved by rows and tier, and every
/// kernel the product or adapter does not suit (each module's `supports`) replaced by its
/// fallback.
fn resolve(ctx: &GpuContext, variant: MatmulVariant, x: &MatView, m: usize, lin: &Linear) -> MatmulVariant {
    use MatmulVariant as V;
    let subgroups = ctx.features.contains(wgpu::Features::SUBGROUP);
    let v = match variant {
        V::Cpu if m <= GEMV_MAX_ROWS => V::CpuGemv,
        V::Cpu => V::CpuTilesXTexture,
        V::Gpu if m <= GEMV_MAX_ROWS && subgroups => V::GpuGemv,
        V::Gpu => match ctx.tier {
            KernelTier::GpuCoop => V::GpuCoop,
            KernelTier::GpuF16 => V::GpuTilesF16,
            _ => V::GpuTiles,
        },
        v => v,
    };
    match v {
        V::CpuTiles | V::CpuTilesXTexture | V::CpuGemv if !cpu_tiles::supports(ctx, x, m, lin) => V::GpuTiles64,
        V::CpuTilesXTexture if !cpu_tiles::x_texture_supports(ctx, x, m, lin) => V::CpuTiles,
        V::GpuGemv if !gpu_gemv::supports(ctx) => resolve(ctx, V::GpuTiles, x, m, lin),
        // The adapter's shape: 16x16x16 f16 where listed, else 8x8 f32, else no cooperative
        // matrices. A resolved `GpuCoop` is the 8x8 kernel.
        V::GpuCoop if gpu_coop16::supports(ctx, lin) => V::GpuCoop16,
        V::GpuCoop if !gpu_coop::supports(ctx, lin) => resolve(ctx, V::GpuTilesF16, x, m, lin),
        V::GpuCoop16 if !gpu_coop16::supports(ctx, lin) => resolve(ctx, V::GpuCoop, x, m, lin),
        V::GpuTilesF16 if !gpu_tiles::f16_supports(ctx, lin) => resolve(ctx, V::GpuTiles, x, m, lin),
        V::GpuTiles | V::GpuTilesF16 if !gpu_tiles::supports(lin) => V::GpuTiles64,
        v => v,
    }
}

/// The kernels' ROWS for a block of `rows` (at most 32): `rows` itself up to 16, above that
/// rounded up to a multiple of 4. A padded row costs as much as a real one (the decoder's 10
/// tokens at ROWS 12: 11.4 ms per 10x2048x8192 product with f16 weights, one core; a row is
/// about 0.8 ms of it), and every ROWS is a pipeline of its own (on lavapipe 0.05-0.15 s to
/// create and, on an empty shader cache, 1-24 s at its first dispatch by row class, each prompt
/// length's at load): 20 pipelines per kernel variant. Prompts are mostly short, so the short
/// ones are exact. For products of more than 2^16 weights only: smaller ones run in 8-row
/// blocks with one pipeline (`cpu_tiles::SMALL_WEIGHTS`).
pub fn cpu_rows(rows: usize) -> usize {
    match rows {
        0..=16 => rows.max(1),
        _ => rows.next_multiple_of(4).min(GEMV_MAX_ROWS),
    }
}

/// Whether the adapter binds `format` as a read-only storage texture.
fn storage_texture_readable(ctx: &GpuContext, format: wgpu::TextureFormat) -> bool {
    let f = ctx.adapter.get_texture_format_features(format);
    f.allowed_usages.contains(wgpu::TextureUsages::STORAGE_BINDING) && f.flags.contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY)
}

/// The adapter half of `cpu_tiles::supports`: 64-bit integers (the vec4<u64> loads) and
/// subgroups of at least 8 (the broadcasts between a workgroup's 8 lanes).
fn cpu_kernels_run_on(ctx: &GpuContext) -> bool {
    ctx.features.contains(wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64) && ctx.info.subgroup_min_size >= 8
}

/// Dispatch `rows` output rows from row `start` in blocks of `tile` rows (workgroup y) and
/// `col_groups` column tiles (workgroup x). The kernels index rows from 0, so a later start is
/// expressed by moving the x and y offsets; very tall products are split to respect the
/// per-dimension workgroup limit.
#[allow(clippy::too_many_arguments)]
fn dispatch_rows(
    plan: &mut PlanBuilder,
    pipeline: &Kernel<MatmulParams>,
    params: &MatmulParams,
    bindings: &[Binding],
    start: usize,
    rows: usize,
    tile: usize,
    col_groups: usize,
) -> Result<()> {
    let max = plan.ctx().limits.max_compute_workgroups_per_dimension.max(1) as usize;
    if col_groups > max {
        return Err(Error::shape("matmul", format!("{col_groups} column tiles exceed the {max} workgroup limit")));
    }
    let chunk = max * tile;
    let mut r = start;
    while r < start + rows {
        let count = chunk.min(start + rows - r);
        let p = MatmulParams {
            m: count as u32,
            x_offset: params.x_offset + (r * params.ldx as usize) as u32,
            y_offset: params.y_offset + (r * params.ldy as usize) as u32,
            ..*params
        };
        plan.dispatch_bound(pipeline, &p, bindings.to_vec(), [col_groups as u32, count.div_ceil(tile) as u32, 1]);
        r += count;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn transpose(v: &[f32], rows: usize, cols: usize) -> Vec<f32> {
        let mut out = vec![0.0; v.len()];
        for r in 0..rows {
            for c in 0..cols {
                out[c * rows + r] = v[r * cols + c];
            }
        }
        out
    }

    /// The panels of a file's `[N, K]` rows, scaled and with gate blocks interleaved in the same
    /// pass, equal those of the weight scaled, interleaved and transposed first (the layout the
    /// kernels read), bit for bit; on one thread and on several (2^20 values or more), with K and
    /// N multiples of 64 or not.
    #[test]
    fn panels_from_file_rows_equal_panels_of_the_transposed_weight() {
        for (k, n, groups, scale) in [(5, 3, 1, 1.0), (70, 36, 4, 1.0), (64, 128, 1, 0.37), (1100, 1000, 4, -0.8), (2048, 520, 1, 1.0)] {
            let v: Vec<f32> = (0..k * n).map(|i| ((i * 7919 % 1000) as f32 - 500.0) * 1e-3).collect();
            let mut want = v.iter().map(|x| if scale == 1.0 { *x } else { x * scale }).collect::<Vec<f32>>();
            let per = n / groups;
            want = (0..n).flat_map(|c| want[((c % groups) * per + c / groups) * k..][..k].to_vec()).collect();
            let want = transpose(&want, n, k);
            let rows = WeightValues::Rows { values: &v, scale, groups };
            let mut got = vec![f32::NAN; k * n.next_multiple_of(PANEL)];
            fill_panels(&Sink::slice(&mut got), rows, k, n, |x| x);
            assert!(got.iter().zip(f32_panels(&want, k, n)).all(|(a, b)| a.to_bits() == b.to_bits()), "f32 {k}x{n} groups {groups}");
            let mut got = vec![0u16; k * n.next_multiple_of(PANEL)];
            fill_panels(&Sink::slice(&mut got), rows, k, n, |x| half::f16::from_f32(x).to_bits());
            assert_eq!(got, f16_panels(&want, k, n), "f16 {k}x{n} groups {groups}");
        }
    }

    /// Values that do not match the shape, or outputs that do not split into the gate blocks,
    /// are errors naming the weight (never a panic in the panel loops).
    #[test]
    fn weight_values_of_the_wrong_size_are_errors() {
        let v = vec![0.0; 12];
        assert!(WeightValues::Rows { values: &v, scale: 1.0, groups: 1 }.check("w", 4, 3).is_ok());
        let e = WeightValues::Rows { values: &v, scale: 1.0, groups: 1 }.check("w", 4, 4).unwrap_err().to_string();
        assert!(e.contains("linear weight w") && e.contains("12 values for [4, 4]"), "{e}");
        let e = WeightValues::Rows { values: &v, scale: 1.0, groups: 2 }.check("w", 4, 3).unwrap_err().to_string();
        assert!(e.contains("gate blocks"), "{e}");
        assert!(WeightValues::Rows { values: &v, scale: 1.0, groups: 0 }.check("w", 4, 3).is_err());
        assert!(WeightValues::Transposed(&v).check("w", 3, 4).is_ok());
    }
}
