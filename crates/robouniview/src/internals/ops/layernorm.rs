//! LayerNorm over the last dimension, with or without bias.

use super::matmul::MatView;
use super::params::LayerNormParams;
use super::{groups_for, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, AdapterKind, GpuContext, GpuTensor, PlanBuilder};

/// Which LayerNorm kernel: chosen by adapter kind unless forced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LayerNormVariant {
    /// One row per invocation (`layernorm.wgsl`): any layout.
    Generic,
    /// One row per 8-lane workgroup, vec4 loads, subgroup sums (`layernorm_cpu.wgsl`), for CPU
    /// adapters. Needs subgroups of at least 8 and a vec4-aligned layout; otherwise `Generic`.
    Cpu,
}

impl LayerNormVariant {
    pub fn for_kind(kind: AdapterKind) -> Self {
        match kind {
            AdapterKind::Cpu => Self::Cpu,
            AdapterKind::Gpu => Self::Generic,
        }
    }
}

/// A LayerNorm's parameters on the GPU.
#[derive(Clone, Debug)]
pub struct LayerNormW {
    pub gamma: GpuTensor,
    pub beta: Option<GpuTensor>,
    pub eps: f32,
}

/// Record `y[0..rows] = LN(x[0..rows])`.
pub fn layernorm(plan: &mut PlanBuilder, x: MatView, rows: usize, ln: &LayerNormW, y: MatView) -> Result<()> {
    layernorm_groups(plan, x, rows, 1, ln, y)
}

/// Record `groups` LayerNorms side by side in one dispatch: each row's first `groups * dim`
/// values are `groups` vectors of `dim` (dim = gamma's length / groups), vector g normalised with
/// gamma and beta `g * dim .. (g + 1) * dim` (MPT's q and k LayerNorms over one qkv row: their
/// gammas concatenated, one dispatch instead of two).
pub fn layernorm_groups(plan: &mut PlanBuilder, x: MatView, rows: usize, groups: usize, ln: &LayerNormW, y: MatView) -> Result<()> {
    let variant = LayerNormVariant::for_kind(plan.ctx().kind);
    layernorm_groups_with(plan, variant, x, rows, groups, ln, y)
}

/// [`layernorm`] with the kernel forced (tests and benchmarks).
pub fn layernorm_with(
    plan: &mut PlanBuilder,
    variant: LayerNormVariant,
    x: MatView,
    rows: usize,
    ln: &LayerNormW,
    y: MatView,
) -> Result<()> {
    layernorm_groups_with(plan, variant, x, rows, 1, ln, y)
}

/// [`layernorm_groups`] with the kernel forced (tests and benchmarks).
pub fn layernorm_groups_with(
    plan: &mut PlanBuilder,
    variant: LayerNormVariant,
    x: MatView,
    rows: usize,
    groups: usize,
    ln: &LayerNormW,
    y: MatView,
) -> Result<()> {
    let width = ln.gamma.numel();
    if groups == 0 || !width.is_multiple_of(groups) || ln.beta.as_ref().is_some_and(|b| b.numel() != width) {
        let beta = ln.beta.as_ref().map(|b| b.numel());
        return Err(Error::shape("layernorm", format!("{groups} groups over gamma of {width} (beta {beta:?})")));
    }
    let dim = width / groups;
    for (what, v) in [("input", &x), ("output", &y)] {
        let need = if rows == 0 { Some(0) } else { (rows - 1).checked_mul(v.ld).and_then(|r| r.checked_add(v.offset)?.checked_add(width)) };
        if need.is_none_or(|n| n > v.t.numel()) || v.ld < width {
            return Err(Error::shape("layernorm", format!("{what}: {rows}x{groups}x{dim} exceeds tensor {:?}", v.t.shape)));
        }
    }
    let ctx = plan.ctx();
    let u = |what, v| u32_of("layernorm", what, v);
    let params = LayerNormParams {
        rows: u("rows", rows)?,
        dim: u("dim", dim)?,
        groups: u("groups", groups)?,
        flags: u32::from(ln.beta.is_some()),
        eps: ln.eps,
        x_offset: u("x offset", x.offset)?,
        ldx: u("x stride", x.ld)?,
        y_offset: u("y offset", y.offset)?,
        ldy: u("y stride", y.ld)?,
    };
    let beta = ln.beta.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let buffers = [&x.t.buffer, &ln.gamma.buffer, beta, &y.t.buffer];
    if variant == LayerNormVariant::Cpu && cpu_kernel_fits(ctx, dim, &x, &y) {
        let pipeline = ctx.kernel(&kernels::LAYERNORM_CPU, &[])?;
        plan.dispatch(&pipeline, &params, &buffers, groups_1d(ctx, u("rows x groups", rows * groups)?));
        return Ok(());
    }
    let pipeline = ctx.kernel(&kernels::LAYERNORM, &[])?;
    plan.dispatch(&pipeline, &params, &buffers, groups_for("layernorm", ctx, rows * groups)?);
    Ok(())
}

/// Whether `layernorm_cpu.wgsl` can run: it reads rows as vec4 and sums over a workgroup of 8
/// with subgroup operations, so dim, offsets and strides must be multiples of 4 and the
/// adapter's subgroups at least 8 wide.
fn cpu_kernel_fits(ctx: &GpuContext, dim: usize, x: &MatView, y: &MatView) -> bool {
    ctx.features.contains(wgpu::Features::SUBGROUP)
        && ctx.info.subgroup_min_size >= 8
        && [dim, x.offset, x.ld, y.offset, y.ld].iter().all(|v| v % 4 == 0)
}
