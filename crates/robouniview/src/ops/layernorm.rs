//! LayerNorm over the last dimension, with or without bias.

use super::matmul::MatView;
use super::params::LayerNormParams;
use super::{groups_for, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{kernels, GpuTensor, PlanBuilder};

/// A LayerNorm's parameters on the GPU.
#[derive(Clone, Debug)]
pub struct LayerNormW {
    pub gamma: GpuTensor,
    pub beta: Option<GpuTensor>,
    pub eps: f32,
}

/// Record `y[0..rows] = LN(x[0..rows])`.
pub fn layernorm(plan: &mut PlanBuilder, x: MatView, rows: usize, ln: &LayerNormW, y: MatView) -> Result<()> {
    let dim = ln.gamma.numel();
    for (what, v) in [("input", &x), ("output", &y)] {
        let need = if rows == 0 { Some(0) } else { (rows - 1).checked_mul(v.ld).and_then(|r| r.checked_add(v.offset)?.checked_add(dim)) };
        if need.is_none_or(|n| n > v.t.numel()) || v.ld < dim {
            return Err(Error::shape("layernorm", format!("{what}: {rows}x{dim} exceeds tensor {:?}", v.t.shape)));
        }
    }
    let ctx = plan.ctx();
    let u = |what, v| u32_of("layernorm", what, v);
    let params = LayerNormParams {
        rows: u("rows", rows)?,
        dim: u("dim", dim)?,
        flags: u32::from(ln.beta.is_some()),
        eps: ln.eps,
        x_offset: u("x offset", x.offset)?,
        ldx: u("x stride", x.ld)?,
        y_offset: u("y offset", y.offset)?,
        ldy: u("y stride", y.ld)?,
    };
    let beta = ln.beta.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let pipeline = ctx.kernel(&kernels::LAYERNORM, &[])?;
    plan.dispatch(&pipeline, &params, &[&x.t.buffer, &ln.gamma.buffer, beta, &y.t.buffer], groups_for("layernorm", ctx, rows)?);
    Ok(())
}
