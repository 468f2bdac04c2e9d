//! y = act(x w + b) (+ y): the one matmul every Linear layer runs through.
//!
//! Weights are stored transposed, `[K, N]` (nn.Linear keeps `[N, K]`), so that consecutive output
//! columns are consecutive in memory and a thread can load them as vec4.
//!
//! Weights are stored as f32 or, optionally, f16 ([`WeightStorage`]): half the memory and half
//! the weight traffic. Uploaded weights are laid out in 64-column panels (see [`f32_panels`],
//! [`f16_panels`]): the columns a workgroup of the tiled kernels computes are then one
//! contiguous stream. Weights that other kernels write (cosFormer's per-head kv) stay `[K, N]`
//! rows ([`WeightStorage::F32`]). Every kernel has a variant per layout (`matmul_*`,
//! `matmul_*_panels`, `matmul_*_f16`, the `W` define of `shaders/matmul_*.wgsl`); the f16 ones
//! widen the halves with `unpack2x16float` (core WGSL, so no adapter feature is needed): x,
//! bias, y and the accumulation stay f32.

pub use super::params::Activation;
use super::params::{MatmulParams, MATMUL_ACCUMULATE, MATMUL_HAS_BIAS, TEXTURE_WIDTH};
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, AdapterKind, Binding, GpuContext, GpuTensor, KernelTier, PlanBuilder};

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
    /// `gpu-coop`), [`Self::GpuTilesF16`] (tiers `gpu-f16` and up, f16 weights) or
    /// [`Self::GpuTiles`].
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
    /// Cooperative 8x8 f32 matrices (`matmul_gpu_coop.wgsl`, unproven). Panel weights and an
    /// adapter with 8x8x8 f32 cooperative matrices; otherwise `GpuTilesF16`.
    GpuCoop,
}

/// Products of at most this many rows run the row-vector kernel on the CPU family.
pub const GEMV_MAX_ROWS: usize = 32;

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

/// How a Linear layer's weight is stored on the GPU. As an upload option (`PolicyOptions`,
/// [`Linear::upload`]) it is the precision, f32 or f16; a [`Linear`] records the layout too.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightStorage {
    /// One f32 per weight. A `Linear` with this storage holds `[K, N]` rows, the layout other
    /// kernels write; [`Linear::upload`] lays f32 weights out as [`Self::F32Panels`].
    #[default]
    F32,
    /// Rounded to f16 (round to nearest even), two per u32, in 64-column panels: half the
    /// memory and traffic. The kernels widen each half to f32 and accumulate in f32.
    F16,
    /// One f32 per weight in 64-column panels (see [`f32_panels`]): what f32 weights are
    /// uploaded as.
    F32Panels,
    /// [`Self::F32Panels`], plus the same bytes in a read-only storage texture that the CPU
    /// kernels (`matmul_cpu_texture`, `matmul_cpu_gemv_texture`) read instead of the buffer: on
    /// lavapipe a texel load costs about half a storage load with a computed offset
    /// (docs/kernels.md, "Weights through textures"). Every other kernel reads the buffer, so the
    /// weight takes twice the memory. Weights too large for one texture are uploaded as
    /// [`Self::F32Panels`].
    F32Texture,
    /// The texture of [`Self::F32Texture`] alone, no buffer: what every f32 weight is loaded as
    /// on the `cpu` tier (see [`texture_only_supported`]), where every product runs a CPU kernel.
    /// Any other kernel has no weights to read, so a product that resolves to one (a forced
    /// variant) is an error. Weights too large for one texture are uploaded as
    /// [`Self::F32Panels`].
    F32TextureOnly,
    /// [`Self::F16`], plus the same bytes in a read-only rgba32uint storage texture (8 halves per
    /// texel) that the CPU kernels read instead of the buffer (`matmul_cpu_f16_texture`,
    /// `matmul_cpu_gemv_f16_texture`). Weights too large for one texture are uploaded as
    /// [`Self::F16`].
    F16Texture,
    /// The texture of [`Self::F16Texture`] alone, no buffer: what f16 weights asked for as
    /// [`Self::F16Texture`] are loaded as on the `cpu` tier (see [`texture_only_supported`]).
    /// Weights too large for one texture are uploaded as [`Self::F16`].
    F16TextureOnly,
}

impl WeightStorage {
    /// Bytes of a `[K, N]` weight in this storage (panels: N padded to a multiple of 64).
    pub fn bytes(self, k: usize, n: usize) -> usize {
        match self {
            Self::F32 => k * n * 4,
            Self::F16 | Self::F16Texture | Self::F16TextureOnly => k * n.next_multiple_of(PANEL) * 2,
            Self::F32Panels | Self::F32Texture | Self::F32TextureOnly => k * n.next_multiple_of(PANEL) * 4,
        }
    }

    /// The `W` define of the matmul templates: 0 f32 rows, 1 f32 panels, 2 f16 panels.
    fn layout(self) -> usize {
        match self {
            Self::F32 => 0,
            Self::F32Panels | Self::F32Texture | Self::F32TextureOnly => 1,
            Self::F16 | Self::F16Texture | Self::F16TextureOnly => 2,
        }
    }

    /// Whether the weight is held as a texture alone, with no buffer.
    pub fn texture_only(self) -> bool {
        matches!(self, Self::F32TextureOnly | Self::F16TextureOnly)
    }

    /// Whether the weight is stored as halves.
    pub fn is_f16(self) -> bool {
        matches!(self, Self::F16 | Self::F16Texture | Self::F16TextureOnly)
    }
}

/// A linear layer on the GPU: `w_t` is `[K, N]`, `bias` `[N]` (always f32). With panel storage
/// ([`WeightStorage::F16`], [`WeightStorage::F32Panels`]) `w_t.shape` is still `[K, N]` but its
/// buffer holds panels (see the module docs): it is read by the matmul kernels only, not by
/// [`GpuContext::read`].
#[derive(Clone, Debug)]
pub struct Linear {
    pub w_t: GpuTensor,
    pub bias: Option<GpuTensor>,
    pub storage: WeightStorage,
    /// The weight's panels as a texture ([`WeightStorage::F32Texture`], [`WeightStorage::F32TextureOnly`];
    /// with the latter `w_t.buffer` is the context's 16-byte placeholder).
    pub texture: Option<wgpu::TextureView>,
}

impl Linear {
    pub fn k(&self) -> usize {
        self.w_t.shape[0]
    }
    pub fn n(&self) -> usize {
        self.w_t.shape[1]
    }

    /// Upload a `[K, N]` (already transposed) f32 weight in `storage`, in 64-column panels
    /// (f16: rounded to nearest even by `half`'s `f16::from_f32`; f32 becomes [`WeightStorage::F32Panels`]).
    pub fn upload(
        ctx: &GpuContext,
        label: &str,
        k: usize,
        n: usize,
        w_t: &[f32],
        bias: Option<GpuTensor>,
        storage: WeightStorage,
    ) -> Result<Self> {
        if w_t.len() != k * n {
            return Err(Error::BadInput {
                what: format!("linear weight {label}"),
                message: format!("{} values for [{k}, {n}]", w_t.len()),
            });
        }
        let (buffer, storage, texture) = match storage {
            WeightStorage::F32 | WeightStorage::F32Panels => {
                (ctx.upload_bytes(label, bytemuck::cast_slice(&f32_panels(w_t, k, n)))?, WeightStorage::F32Panels, None)
            }
            WeightStorage::F32Texture | WeightStorage::F32TextureOnly => {
                let only = storage == WeightStorage::F32TextureOnly;
                let kinds = [WeightStorage::F32TextureOnly, WeightStorage::F32Texture, WeightStorage::F32Panels];
                upload_textured(ctx, label, f32_panels(w_t, k, n), wgpu::TextureFormat::Rgba32Float, only, kinds)?
            }
            WeightStorage::F16Texture | WeightStorage::F16TextureOnly => {
                let only = storage == WeightStorage::F16TextureOnly;
                let kinds = [WeightStorage::F16TextureOnly, WeightStorage::F16Texture, WeightStorage::F16];
                upload_textured(ctx, label, f16_panels(w_t, k, n), wgpu::TextureFormat::Rgba32Uint, only, kinds)?
            }
            WeightStorage::F16 => (ctx.upload_bytes(label, bytemuck::cast_slice(&f16_panels(w_t, k, n)))?, WeightStorage::F16, None),
        };
        Ok(Self { w_t: GpuTensor { buffer, shape: vec![k, n] }, bias, storage, texture })
    }
}

/// `panels` as a texture of `format`, with a buffer beside it unless `only`; a weight too large
/// for one texture gets the buffer alone. `kinds`: the storage of each outcome (texture only,
/// texture and buffer, buffer only).
fn upload_textured<T: bytemuck::Pod + Default>(
    ctx: &GpuContext,
    label: &str,
    mut panels: Vec<T>,
    format: wgpu::TextureFormat,
    only: bool,
    kinds: [WeightStorage; 3],
) -> Result<(wgpu::Buffer, WeightStorage, Option<wgpu::TextureView>)> {
    let len = panels.len();
    let texture = texture_upload(ctx, label, &mut panels, format)?;
    let values = bytemuck::cast_slice(&panels[..len]);
    Ok(match texture {
        Some(t) if only => (ctx.dummy().clone(), kinds[0], Some(t)),
        Some(t) => (ctx.upload_bytes(label, values)?, kinds[1], Some(t)),
        None => (ctx.upload_bytes(label, values)?, kinds[2], None),
    })
}

/// `values` (f32 or f16 panels) as a texture of `format` (rgba32float, or rgba32uint for halves:
/// 16 bytes a texel either way), rows of [`TEXTURE_WIDTH`] texels, the last row padded with zeros
/// (in `values` itself: a weight is not copied again); `None`, `values` untouched, when it would
/// be taller than the context allows.
fn texture_upload<T: bytemuck::Pod + Default>(
    ctx: &GpuContext,
    label: &str,
    values: &mut Vec<T>,
    format: wgpu::TextureFormat,
) -> Result<Option<wgpu::TextureView>> {
    let per_texel = 16 / std::mem::size_of::<T>();
    let width = TEXTURE_WIDTH as usize;
    let height = values.len().div_ceil(per_texel * width).max(1);
    if width > ctx.limits.max_texture_dimension_2d as usize || height > ctx.limits.max_texture_dimension_2d as usize {
        return Ok(None);
    }
    values.resize(height * width * per_texel, T::default());
    let texture = ctx.create_texture(label, width as u32, height as u32, format)?;
    let size = texture.size();
    ctx.queue.write_texture(
        wgpu::TexelCopyTextureInfo { texture: &texture, mip_level: 0, origin: wgpu::Origin3d::ZERO, aspect: wgpu::TextureAspect::All },
        bytemuck::cast_slice(values),
        wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(TEXTURE_WIDTH * 16), rows_per_image: Some(height as u32) },
        size,
    );
    // Staged like buffer uploads, so a model's textures do not pile up in the queue.
    ctx.note_upload(std::mem::size_of_val(values.as_slice()) as u64)?;
    Ok(Some(texture.create_view(&wgpu::TextureViewDescriptor::default())))
}

/// Whether `ctx` can hold weights as textures alone ([`WeightStorage::F32TextureOnly`],
/// [`WeightStorage::F16TextureOnly`]): the `cpu` tier, whose kernels are the ones that read them,
/// on an adapter where they run (64-bit integers, subgroups of 8 or more, as `cpu_kernels_fit`
/// asks) and that offers read-only storage textures of rgba32float and rgba32uint. On that tier
/// every product resolves to a CPU kernel: the family's choice, and storage buffers end on 32-byte
/// boundaries (`GpuContext::check_buffer_size`), so `cpu_kernels_fit` holds for every x view.
pub fn texture_only_supported(ctx: &GpuContext) -> bool {
    ctx.tier == KernelTier::Cpu
        && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Float)
        && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Uint)
        && cpu_kernels_run_on(ctx)
}

/// What a weight asked for in `storage` is uploaded as, `texture_only` being
/// [`texture_only_supported`] for the context: there, every product runs a CPU kernel, and those
/// read weights from a texture faster than from a buffer, so f32 weights are held as the texture
/// alone ([`WeightStorage::F32TextureOnly`]; docs/kernels.md, "Weights through textures"), and
/// f16 weights too ([`WeightStorage::F16TextureOnly`]: one rgba32uint texel holds a lane's 8
/// halves, one load where f32 takes two; docs/kernels.md, "f16 weights as textures by default").
/// The model loader and `bench --matmul` both go through here.
pub fn loaded_storage(storage: WeightStorage, texture_only: bool) -> WeightStorage {
    match storage {
        WeightStorage::F32 | WeightStorage::F32Panels | WeightStorage::F32Texture if texture_only => WeightStorage::F32TextureOnly,
        WeightStorage::F16 | WeightStorage::F16Texture if texture_only => WeightStorage::F16TextureOnly,
        s => s,
    }
}

/// Width of the column panels of uploaded weights: the tile width of the `matmul_cpu` and
/// `matmul_gpu` kernels, half that of `matmul_cpu_gemv`.
pub const PANEL: usize = 64;

/// A `[K, N]` matrix in 64-column panels, panel after panel, each K rows of 64 values: element
/// (k, n) is value `((n / 64) * K + k) * 64 + n % 64`, N padded with zero columns to a multiple
/// of 64, each value converted by `f`.
fn panels<T: Copy + Default>(w_t: &[f32], k: usize, n: usize, f: impl Fn(f32) -> T) -> Vec<T> {
    let np = n.next_multiple_of(PANEL);
    let mut out = vec![T::default(); k * np];
    for (r, row) in w_t.chunks_exact(n.max(1)).take(k).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[((c / PANEL) * k + r) * PANEL + c % PANEL] = f(v);
        }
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
/// after the product: in the row-vector kernels' `LSTM` variants where the product resolves to
/// one on panels or textures, else the product and `lstm_cell`.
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
    let w = lin.storage.layout();
    let variant = resolve(ctx, variant, &x, m, lin);
    if let Some(cell) = lstm {
        if !matches!(variant, MatmulVariant::CpuGemv | MatmulVariant::GpuGemv) || w == 0 {
            // No LSTM variant for this kernel or for `[K, N]` rows.
            record(plan, variant, x, m, lin, y, act, accumulate, None)?;
            return super::lstm_cell(plan, y.t, y.offset, cell.c, cell.h, cell.h_offset, false);
        }
    }
    let need = lin.storage.bytes(k, n) as u64;
    if !lin.storage.texture_only() && lin.w_t.buffer.size() < need {
        return Err(Error::shape(
            "matmul",
            format!("weight {:?} in {:?} needs {need} bytes, its buffer has {}", lin.w_t.shape, lin.storage, lin.w_t.buffer.size()),
        ));
    }
    let bias = lin.bias.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let buffers = [&x.t.buffer, &lin.w_t.buffer, bias, &y.t.buffer];
    let mut bindings: Vec<Binding> = buffers.iter().map(|b| Binding::Buffer((*b).clone())).collect();
    if let Some(c) = &lstm {
        bindings.extend([Binding::Buffer(c.c.buffer.clone()), Binding::Buffer(c.h.buffer.clone())]);
    }
    let cpu_variant = matches!(variant, MatmulVariant::CpuTiles | MatmulVariant::CpuTilesXTexture | MatmulVariant::CpuGemv);
    if lin.storage.texture_only() && (!cpu_variant || lin.texture.is_none()) {
        return Err(Error::shape(
            "matmul",
            format!(
                "weight {:?} is stored only as a texture, which only the CPU kernels read, but this {m}-row product resolves to {variant:?}",
                lin.w_t.shape
            ),
        ));
    }
    let x_aligned = x.offset.is_multiple_of(8) && x.ld.is_multiple_of(8);
    let k_tail = if k % 8 != 0 { 1.0 } else { 0.0 };
    match variant {
        MatmulVariant::Naive => {
            let pipeline =
                ctx.kernel(pick(&[&kernels::MATMUL_NAIVE, &kernels::MATMUL_NAIVE_PANELS, &kernels::MATMUL_NAIVE_F16], w), &[])?;
            plan.dispatch(&pipeline, &params, &buffers, groups_1d(ctx, (m * n).div_ceil(64) as u32));
        }
        MatmulVariant::CpuTiles | MatmulVariant::CpuTilesXTexture | MatmulVariant::CpuGemv => {
            // Blocks of 32 rows, then the remainder with its own ROWS (`cpu_rows`; 257 rows:
            // 8 x 32 + 1). Each ROWS is a pipeline of its own, compiled on first use (a
            // few seconds on lavapipe).
            let mut params = params;
            let tiles = variant != MatmulVariant::CpuGemv;
            let (source, cols) = if variant == MatmulVariant::CpuTilesXTexture {
                // x's floats from its first element on, copied into the context's x texture.
                let texels = x_texels(&x, m, k);
                let (texture, view) = ctx.matmul_x_texture(TEXTURE_WIDTH, texels.div_ceil(TEXTURE_WIDTH as usize) as u32)?;
                plan.copy_to_texture(&x.t.buffer, x.offset as u64 * 4, texels as u32, &texture);
                params.x_offset = 0;
                bindings[0] = Binding::Texture(view);
                match &lin.texture {
                    Some(t) => {
                        bindings[1] = Binding::Texture(t.clone());
                        let f16 = lin.storage.is_f16();
                        (if f16 { &kernels::MATMUL_CPU_F16_TEXTURE_XTEX } else { &kernels::MATMUL_CPU_TEXTURE_XTEX }, CPU_COLS)
                    }
                    // f16 panels in a buffer (`x_texture_fits` lets nothing else through).
                    None => (&kernels::MATMUL_CPU_F16_XTEX, CPU_COLS),
                }
            } else if let Some(t) = &lin.texture {
                bindings[1] = Binding::Texture(t.clone());
                match (tiles, lin.storage.is_f16(), lstm.is_some()) {
                    (true, false, _) => (&kernels::MATMUL_CPU_TEXTURE, CPU_COLS),
                    (true, true, _) => (&kernels::MATMUL_CPU_F16_TEXTURE, CPU_COLS),
                    (false, false, false) => (&kernels::MATMUL_CPU_GEMV_TEXTURE, GEMV_COLS),
                    (false, true, false) => (&kernels::MATMUL_CPU_GEMV_F16_TEXTURE, GEMV_COLS),
                    (false, false, true) => (&kernels::MATMUL_CPU_GEMV_LSTM_TEXTURE, GEMV_COLS),
                    (false, true, true) => (&kernels::MATMUL_CPU_GEMV_LSTM_F16_TEXTURE, GEMV_COLS),
                }
            } else if lstm.is_some() {
                // Panels: rows ran the unfused path above.
                (if lin.storage.is_f16() { &kernels::MATMUL_CPU_GEMV_LSTM_F16 } else { &kernels::MATMUL_CPU_GEMV_LSTM_PANELS }, GEMV_COLS)
            } else if tiles {
                (pick(&[&kernels::MATMUL_CPU, &kernels::MATMUL_CPU_PANELS, &kernels::MATMUL_CPU_F16], w), CPU_COLS)
            } else {
                (pick(&[&kernels::MATMUL_CPU_GEMV, &kernels::MATMUL_CPU_GEMV_PANELS, &kernels::MATMUL_CPU_GEMV_F16], w), GEMV_COLS)
            };
            let bulk = m / CPU_ROWS * CPU_ROWS;
            for (start, rows, tile) in [(0, bulk, CPU_ROWS), (bulk, m - bulk, cpu_rows(m - bulk))] {
                if rows == 0 {
                    continue;
                }
                let consts = [("ROWS", tile as f64), ("X_ALIGNED", if x_aligned { 1.0 } else { 0.0 }), ("K_TAIL", k_tail)];
                let pipeline = ctx.kernel(source, &consts)?;
                dispatch_rows(plan, &pipeline, &params, &bindings, start, rows, tile, n.div_ceil(cols))?;
            }
        }
        MatmulVariant::GpuGemv => {
            let source = if lstm.is_some() {
                // Panels: rows ran the unfused path above.
                if lin.storage.is_f16() {
                    &kernels::MATMUL_GPU_GEMV_LSTM_F16
                } else {
                    &kernels::MATMUL_GPU_GEMV_LSTM_PANELS
                }
            } else {
                pick(&[&kernels::MATMUL_GPU_GEMV, &kernels::MATMUL_GPU_GEMV_PANELS, &kernels::MATMUL_GPU_GEMV_F16], w)
            };
            // 4 columns per subgroup, 64 / S subgroups per workgroup: enough workgroups for the
            // largest subgroup size S the adapter may use.
            let per_group = (64 / ctx.info.subgroup_max_size.max(1) as usize).max(1);
            let groups = n.div_ceil(4).div_ceil(per_group);
            let bulk = m / GEMV_MAX_ROWS * GEMV_MAX_ROWS;
            for (start, rows, tile) in [(0, bulk, GEMV_MAX_ROWS), (bulk, m - bulk, cpu_rows(m - bulk))] {
                if rows == 0 {
                    continue;
                }
                let pipeline = ctx.kernel(source, &[("ROWS", tile as f64)])?;
                dispatch_rows(plan, &pipeline, &params, &bindings, start, rows, tile, groups)?;
            }
        }
        MatmulVariant::GpuTiles | MatmulVariant::GpuTilesF16 => {
            let source = match (variant, lin.storage) {
                (MatmulVariant::GpuTilesF16, _) => &kernels::MATMUL_GPU_TILES_SHADER_F16,
                (_, s) if s.is_f16() => &kernels::MATMUL_GPU_TILES_F16,
                _ => &kernels::MATMUL_GPU_TILES,
            };
            let pipeline = ctx.kernel(source, &[])?;
            dispatch_rows(plan, &pipeline, &params, &bindings, 0, m, GPU_BIG_TILE, n.div_ceil(GPU_BIG_TILE))?;
        }
        MatmulVariant::GpuCoop => {
            let source = if lin.storage.is_f16() { &kernels::MATMUL_GPU_COOP_F16 } else { &kernels::MATMUL_GPU_COOP };
            let pipeline = ctx.kernel(source, &[("WG", ctx.info.subgroup_max_size.max(1) as f64)])?;
            dispatch_rows(plan, &pipeline, &params, &bindings, 0, m, COOP_TILE, n.div_ceil(COOP_TILE))?;
        }
        MatmulVariant::Cpu | MatmulVariant::Gpu | MatmulVariant::GpuTiles64 => {
            let pipeline = ctx.kernel(pick(&[&kernels::MATMUL_GPU, &kernels::MATMUL_GPU_PANELS, &kernels::MATMUL_GPU_F16], w), &[])?;
            dispatch_rows(plan, &pipeline, &params, &bindings, 0, m, GPU_TILE, n.div_ceil(GPU_TILE))?;
        }
    }
    Ok(())
}

/// The kernel that runs a product: a family (`Cpu`, `Gpu`) resolved by rows and tier, and every
/// kernel the product or adapter does not suit replaced by its fallback.
fn resolve(ctx: &GpuContext, variant: MatmulVariant, x: &MatView, m: usize, lin: &Linear) -> MatmulVariant {
    use MatmulVariant as V;
    let (k, n, storage) = (lin.k(), lin.n(), lin.storage);
    let panels = storage != WeightStorage::F32;
    let subgroups = ctx.features.contains(wgpu::Features::SUBGROUP);
    let f16_ops = ctx.features.contains(wgpu::Features::SHADER_F16) && storage.is_f16();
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
        V::CpuTiles | V::CpuTilesXTexture | V::CpuGemv if !cpu_kernels_fit(ctx, x, m, k, n, storage) => V::GpuTiles64,
        V::CpuTilesXTexture if !x_texture_fits(ctx, x, m, lin) => V::CpuTiles,
        V::GpuGemv if !subgroups => resolve(ctx, V::GpuTiles, x, m, lin),
        V::GpuCoop if !(panels && ctx.has_cooperative_f32_8x8()) => resolve(ctx, V::GpuTilesF16, x, m, lin),
        V::GpuTilesF16 if !f16_ops => resolve(ctx, V::GpuTiles, x, m, lin),
        V::GpuTiles | V::GpuTilesF16 if !panels => V::GpuTiles64,
        v => v,
    }
}

/// The variant of a family for weight layout `w` (rows, f32 panels, f16 panels).
fn pick(family: &[&'static kernels::KernelSource; 3], w: usize) -> &'static kernels::KernelSource {
    family[w]
}

/// Rows of a `matmul_cpu.wgsl` workgroup: up to 32.
const CPU_ROWS: usize = 32;
/// Columns of a `matmul_cpu*` workgroup: 8 lanes x 8 (one panel); `matmul_cpu_gemv*`: 8 lanes x
/// 16 (two panels).
const CPU_COLS: usize = 64;
const GEMV_COLS: usize = 128;
/// Output tile of `matmul_gpu.wgsl`: 64 x 64; `matmul_gpu_tiles.wgsl`: 128 x 128;
/// `matmul_gpu_coop.wgsl`: 32 x 32.
const GPU_TILE: usize = 64;
const GPU_BIG_TILE: usize = 128;
const COOP_TILE: usize = 32;
// The panel kernels find a tile's weights as one or two whole panels.
const _: () = assert!(PANEL == CPU_COLS && PANEL == GPU_TILE && 2 * PANEL == GEMV_COLS && 2 * PANEL == GPU_BIG_TILE);

/// The kernels' ROWS for a block of `rows` (at most 32): `rows` itself up to 16, above that
/// rounded up to a multiple of 4. A padded row costs as much as a real one (the decoder's 10
/// tokens at ROWS 12: 11.4 ms per 10x2048x8192 product with f16 weights, one core; a row is
/// about 0.8 ms of it), and every ROWS is a pipeline of its own (0.3-1.2 s to compile on
/// lavapipe, each prompt length's at load): 20 pipelines per kernel variant. Prompts are mostly
/// short, so the short ones are exact.
pub fn cpu_rows(rows: usize) -> usize {
    match rows {
        0..=16 => rows.max(1),
        _ => rows.next_multiple_of(4).min(GEMV_MAX_ROWS),
    }
}

/// Whether the CPU kernels (`matmul_cpu.wgsl`) can run this product. They read x and w as
/// vec4<u64> (8 floats), so every x value must lie in a whole 32-byte element of its buffer, and
/// `[K, N]` row weights need N % 8 == 0 (w rows then start on 8-float boundaries; panels are
/// padded to 64 columns, and stores check each column). They hand x values between the 8 lanes
/// of a workgroup with subgroup broadcasts, so the adapter must have subgroups of at least 8.
fn cpu_kernels_fit(ctx: &GpuContext, x: &MatView, m: usize, k: usize, n: usize, storage: WeightStorage) -> bool {
    let x_end = (x.offset + (m - 1) * x.ld + k) as u64 * 4;
    let n_ok = n.is_multiple_of(8) || storage != WeightStorage::F32;
    cpu_kernels_run_on(ctx) && n_ok && x_end <= x.t.buffer.size() / 32 * 32
}

/// Texels of x that [`MatmulVariant::CpuTilesXTexture`] copies: its floats from the product's
/// first element to the end of its last row, 4 a texel.
fn x_texels(x: &MatView, m: usize, k: usize) -> usize {
    ((m - 1) * x.ld + k).div_ceil(4)
}

/// Whether [`MatmulVariant::CpuTilesXTexture`] can run this product (given [`cpu_kernels_fit`]):
/// a variant exists for how the weight is held (a texture, or f16 panels in a buffer), x rows start on
/// 8-float boundaries (so a row's 8 values are two whole texels, and the copy starts on a texel),
/// x fits one texture of [`TEXTURE_WIDTH`] texels a row, and the adapter reads rgba32float
/// storage textures. The copy reads at most to the next 16-byte boundary past x's last float,
/// which `cpu_kernels_fit` keeps inside the buffer.
fn x_texture_fits(ctx: &GpuContext, x: &MatView, m: usize, lin: &Linear) -> bool {
    let layout = lin.texture.is_some() || lin.storage == WeightStorage::F16;
    let k = lin.k();
    let aligned = x.offset.is_multiple_of(8) && x.ld.is_multiple_of(8);
    let max = ctx.limits.max_texture_dimension_2d as usize;
    let rows = x_texels(x, m, k).div_ceil(TEXTURE_WIDTH as usize);
    layout && aligned && TEXTURE_WIDTH as usize <= max && rows <= max && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Float)
}

/// Whether the adapter binds `format` as a read-only storage texture.
fn storage_texture_readable(ctx: &GpuContext, format: wgpu::TextureFormat) -> bool {
    let f = ctx.adapter.get_texture_format_features(format);
    f.allowed_usages.contains(wgpu::TextureUsages::STORAGE_BINDING) && f.flags.contains(wgpu::TextureFormatFeatureFlags::STORAGE_READ_ONLY)
}

/// The adapter half of [`cpu_kernels_fit`]: 64-bit integers (the vec4<u64> loads) and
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
    pipeline: &crate::gpu::kernels::Kernel,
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
