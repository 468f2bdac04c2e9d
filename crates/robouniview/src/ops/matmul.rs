//! y = act(x w + b) (+ y): the one matmul every Linear layer runs through.
//!
//! Weights are stored transposed, `[K, N]` (nn.Linear keeps `[N, K]`), so that consecutive output
//! columns are consecutive in memory and a thread can load them as vec4.
//!
//! Weights are stored as f32 or, optionally, f16 ([`WeightStorage`]): half the memory and half
//! the weight traffic. Every kernel has an f16 variant (`matmul_*_f16`, the `F16` branches of
//! `shaders/matmul_*.wgsl`) that widens the halves with `unpack2x16float` (core WGSL, so no
//! adapter feature is needed): x, bias, y and the accumulation stay f32. f16 weights are laid out in 64-column panels (see [`f16_panels`]): the
//! 64 columns a tile of either tiled kernel computes are then one contiguous stream.

pub use super::params::Activation;
use super::params::{MatmulParams, MATMUL_ACCUMULATE, MATMUL_HAS_BIAS};
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, AdapterKind, GpuContext, GpuTensor, PlanBuilder};

/// Which matmul kernel: chosen by adapter kind unless forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulVariant {
    /// One output per invocation: the reference kernel.
    Naive,
    /// Register tiles, no workgroup memory, no barriers: for CPU adapters (lavapipe). Needs
    /// N % 8 == 0, 64-bit integers and subgroups of 8 or more; other products run `Gpu`.
    Cpu,
    /// Workgroup-memory tiles: for GPUs. Takes any shape, offset and stride.
    Gpu,
}

impl MatmulVariant {
    pub fn for_kind(kind: AdapterKind) -> Self {
        match kind {
            AdapterKind::Cpu => Self::Cpu,
            AdapterKind::Gpu => Self::Gpu,
        }
    }
}

/// How a Linear layer's weight is stored on the GPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum WeightStorage {
    /// One f32 per weight.
    #[default]
    F32,
    /// Rounded to f16 (round to nearest even), two per u32: half the memory and traffic. The
    /// kernels widen each half to f32 and accumulate in f32.
    F16,
}

impl WeightStorage {
    /// Bytes of a `[K, N]` weight in this storage (f16: N padded to a multiple of 64, see
    /// [`f16_panels`]).
    pub fn bytes(self, k: usize, n: usize) -> usize {
        match self {
            Self::F32 => k * n * 4,
            Self::F16 => k * n.next_multiple_of(F16_PANEL) * 2,
        }
    }
}

/// A linear layer on the GPU: `w_t` is `[K, N]`, `bias` `[N]` (always f32). With
/// [`WeightStorage::F16`] `w_t.shape` is still `[K, N]` but its buffer holds halves (see the module
/// docs): it is read by the matmul kernels only, not by [`GpuContext::read`].
#[derive(Clone, Debug)]
pub struct Linear {
    pub w_t: GpuTensor,
    pub bias: Option<GpuTensor>,
    pub storage: WeightStorage,
}

impl Linear {
    pub fn k(&self) -> usize {
        self.w_t.shape[0]
    }
    pub fn n(&self) -> usize {
        self.w_t.shape[1]
    }

    /// Upload a `[K, N]` (already transposed) f32 weight in `storage` (f16: rounded to nearest
    /// even, see [`round_f16`]).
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
        let w_t = match storage {
            WeightStorage::F32 => ctx.upload(label, &[k, n], w_t)?,
            WeightStorage::F16 => {
                let halves = f16_panels(w_t, k, n);
                let buffer = ctx.upload_bytes(label, bytemuck::cast_slice(&halves))?;
                GpuTensor { buffer, shape: vec![k, n] }
            }
        };
        Ok(Self { w_t, bias, storage })
    }
}

/// Width of the column panels of f16 weights: the tile width of the `matmul_cpu_f16` and
/// `matmul_gpu_f16` kernels.
pub const F16_PANEL: usize = 64;

/// A `[K, N]` f32 matrix as the f16 weight layout: each half the f32 rounded to nearest even
/// (IEEE binary16, overflow to infinity), in panels of 64 columns, panel after panel, each K rows
/// of 64 halves: element (k, n) is half `((n / 64) * K + k) * 64 + n % 64`. N is padded with zero
/// columns to a multiple of 64. Two halves per u32 on the GPU (little-endian: the lower column in
/// the low 16 bits).
///
/// Why panels: a workgroup of either tiled kernel computes 64 columns, and with panels it reads
/// its weights as one sequential stream. On lavapipe the `[K, N]` row layout (128 bytes per k row
/// of a tile, 2N bytes apart) made the f16 CPU kernel 0.55-0.7x as fast as the f32 one for weights
/// of 4 MB and more although it moves half the bytes; panels make it 1.15-1.6x as fast on the ViT
/// shapes and 1.9-4.5x at M = 12 (see `shaders/matmul_cpu.wgsl`).
pub fn f16_panels(w_t: &[f32], k: usize, n: usize) -> Vec<u16> {
    let np = n.next_multiple_of(F16_PANEL);
    let mut out = vec![0u16; k * np];
    for (r, row) in w_t.chunks_exact(n.max(1)).take(k).enumerate() {
        for (c, &v) in row.iter().enumerate() {
            out[((c / F16_PANEL) * k + r) * F16_PANEL + c % F16_PANEL] = half::f16::from_f32(v).to_bits();
        }
    }
    out
}

/// `v` rounded to f16 (nearest even) and widened back: the values an f16-stored weight holds.
pub fn round_f16(v: &[f32]) -> Vec<f32> {
    v.iter().map(|&x| half::f16::from_f32(x).to_f32()).collect()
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
    let v = MatmulVariant::for_kind(plan.ctx().kind);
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
    let (k, n) = (lin.k(), lin.n());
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
    };
    if m == 0 || n == 0 {
        return Ok(());
    }
    let need = lin.storage.bytes(k, n) as u64;
    if lin.w_t.buffer.size() < need {
        return Err(Error::shape(
            "matmul",
            format!("weight {:?} in {:?} needs {need} bytes, its buffer has {}", lin.w_t.shape, lin.storage, lin.w_t.buffer.size()),
        ));
    }
    let bias = lin.bias.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let buffers = [&x.t.buffer, &lin.w_t.buffer, bias, &y.t.buffer];
    let f16 = lin.storage == WeightStorage::F16;
    match variant {
        MatmulVariant::Naive => {
            let pipeline = ctx.kernel(if f16 { &kernels::MATMUL_NAIVE_F16 } else { &kernels::MATMUL_NAIVE }, &[])?;
            plan.dispatch(&pipeline, &params, &buffers, groups_1d(ctx, (m * n).div_ceil(64) as u32));
        }
        MatmulVariant::Cpu if cpu_tiles_fit(ctx, &x, m, k, n) => {
            // Rows in blocks of 32, then the remainder with the smallest block of 8, 16 or 24 that
            // covers it (257 rows: 8 x 32 + 8 instead of 9 x 32).
            let x_aligned = x.offset.is_multiple_of(8) && x.ld.is_multiple_of(8);
            let bulk = m / CPU_ROWS * CPU_ROWS;
            for (start, rows, tile) in [(0, bulk, CPU_ROWS), (bulk, m - bulk, (m - bulk).next_multiple_of(8))] {
                if rows == 0 {
                    continue;
                }
                let consts = [
                    ("ROWS", tile as f64),
                    ("X_ALIGNED", if x_aligned { 1.0 } else { 0.0 }),
                    ("K_TAIL", if k % 8 != 0 { 1.0 } else { 0.0 }),
                ];
                let pipeline = ctx.kernel(if f16 { &kernels::MATMUL_CPU_F16 } else { &kernels::MATMUL_CPU }, &consts)?;
                dispatch_rows(plan, &pipeline, &params, &buffers, start, rows, tile, n.div_ceil(CPU_COLS))?;
            }
        }
        // Shapes the CPU kernel does not take (N % 8 != 0, no 64-bit integers or 8-wide
        // subgroups) run the portable tiled kernel.
        MatmulVariant::Cpu | MatmulVariant::Gpu => {
            let pipeline = ctx.kernel(if f16 { &kernels::MATMUL_GPU_F16 } else { &kernels::MATMUL_GPU }, &[])?;
            dispatch_rows(plan, &pipeline, &params, &buffers, 0, m, GPU_TILE, n.div_ceil(GPU_TILE))?;
        }
    }
    Ok(())
}

/// Output tile of `matmul_cpu.wgsl`: up to 32 rows by 64 columns (8 lanes x 8 columns).
const CPU_ROWS: usize = 32;
const CPU_COLS: usize = 64;
/// Output tile of `matmul_gpu.wgsl`: 64 x 64.
const GPU_TILE: usize = 64;
// The f16 kernels find a tile's weights as one panel.
const _: () = assert!(F16_PANEL == CPU_COLS && F16_PANEL == GPU_TILE);

/// Whether `matmul_cpu.wgsl` can run this product. It reads x and w as vec4<u64> (8 floats), so
/// w rows must start on 8-float boundaries (N % 8 == 0) and every x value must lie in a whole
/// 32-byte element of its buffer (the `F16` variant reads 8 halves of w as one vec4<u32> and
/// needs the same N % 8 == 0, for its stores of 8 columns, and the same x conditions); it hands
/// x values between the 8 lanes of a workgroup with subgroup broadcasts, so the adapter must have
/// subgroups of at least 8.
fn cpu_tiles_fit(ctx: &GpuContext, x: &MatView, m: usize, k: usize, n: usize) -> bool {
    let features = wgpu::Features::SUBGROUP | wgpu::Features::SHADER_INT64;
    let x_end = (x.offset + (m - 1) * x.ld + k) as u64 * 4;
    ctx.features.contains(features) && ctx.info.subgroup_min_size >= 8 && n.is_multiple_of(8) && x_end <= x.t.buffer.size() / 32 * 32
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
    buffers: &[&wgpu::Buffer],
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
        plan.dispatch(pipeline, &p, buffers, [col_groups as u32, count.div_ceil(tile) as u32, 1]);
        r += count;
    }
    Ok(())
}
