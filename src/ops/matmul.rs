//! y = act(x w + b) (+ y): the one matmul every Linear layer runs through.
//!
//! Weights are stored transposed, `[K, N]` (nn.Linear keeps `[N, K]`), so that consecutive output
//! columns are consecutive in memory and a thread can load them as vec4.

use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, AdapterKind, GpuTensor, PlanBuilder};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    None = 0,
    QuickGelu = 1,
    Gelu = 2,
    Relu = 3,
    Tanh = 4,
    Sigmoid = 5,
}

/// Which matmul kernel: chosen by adapter kind unless forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MatmulVariant {
    /// One output per invocation: the reference kernel.
    Naive,
    /// Register tiles, no workgroup memory, no barriers: for CPU adapters (lavapipe).
    Cpu,
    /// Workgroup-memory tiles: for GPUs.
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

/// A linear layer on the GPU: `w_t` is `[K, N]`, `bias` `[N]`.
#[derive(Clone, Debug)]
pub struct Linear {
    pub w_t: GpuTensor,
    pub bias: Option<GpuTensor>,
}

impl Linear {
    pub fn k(&self) -> usize {
        self.w_t.shape[0]
    }
    pub fn n(&self) -> usize {
        self.w_t.shape[1]
    }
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

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    m: u32,
    n: u32,
    k: u32,
    flags: u32,
    x_offset: u32,
    ldx: u32,
    y_offset: u32,
    ldy: u32,
}

fn check_view(what: &str, v: &MatView, rows: usize, cols: usize) -> Result<()> {
    let need = if rows == 0 { 0 } else { v.offset + (rows - 1) * v.ld + cols };
    if v.ld < cols || need > v.t.numel() {
        return Err(Error::Gpu(format!(
            "matmul {what}: {rows}x{cols} at offset {} stride {} exceeds tensor {:?}",
            v.offset, v.ld, v.t.shape
        )));
    }
    Ok(())
}

/// Record `y[0..m] = act(x[0..m] w + b)` (`accumulate`: `y += ...`, a fused residual add).
pub fn matmul(
    plan: &mut PlanBuilder,
    x: MatView,
    m: usize,
    lin: &Linear,
    y: MatView,
    act: Activation,
    accumulate: bool,
) -> Result<()> {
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
            return Err(Error::Gpu(format!("matmul bias has {} values for {n} outputs", b.numel())));
        }
    }
    let ctx = plan.ctx();
    let flags = act as u32 | if lin.bias.is_some() { 0x100 } else { 0 } | if accumulate { 0x200 } else { 0 };
    let params = Params {
        m: m as u32,
        n: n as u32,
        k: k as u32,
        flags,
        x_offset: x.offset as u32,
        ldx: x.ld as u32,
        y_offset: y.offset as u32,
        ldy: y.ld as u32,
    };
    let bias = lin.bias.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let buffers = [&x.t.buffer, &lin.w_t.buffer, bias, &y.t.buffer];
    let (kernel, groups) = match variant {
        MatmulVariant::Naive => (&kernels::MATMUL_NAIVE, groups_1d(ctx, (m * n).div_ceil(64) as u32)),
        MatmulVariant::Cpu => (&kernels::MATMUL_CPU, groups_1d(ctx, (m * n).div_ceil(64) as u32)),
        MatmulVariant::Gpu => (&kernels::MATMUL_GPU, groups_1d(ctx, (m * n).div_ceil(64) as u32)),
    };
    let pipeline = ctx.kernel(kernel, &[])?;
    plan.dispatch(&pipeline, &params, &buffers, groups);
    Ok(())
}
