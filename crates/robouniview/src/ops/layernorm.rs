//! LayerNorm over the last dimension, with or without bias.

use super::matmul::MatView;
use super::params::LayerNormParams;
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuTensor, PlanBuilder};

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
        let need = if rows == 0 { 0 } else { v.offset + (rows - 1) * v.ld + dim };
        if need > v.t.numel() || v.ld < dim {
            return Err(Error::shape("layernorm", format!("{what}: {rows}x{dim} exceeds tensor {:?}", v.t.shape)));
        }
    }
    let ctx = plan.ctx();
    let params = LayerNormParams {
        rows: rows as u32,
        dim: dim as u32,
        flags: ln.beta.is_some() as u32,
        eps: ln.eps,
        x_offset: x.offset as u32,
        ldx: x.ld as u32,
        y_offset: y.offset as u32,
        ldy: y.ld as u32,
    };
    let beta = ln.beta.as_ref().map(|b| &b.buffer).unwrap_or(ctx.dummy());
    let pipeline = ctx.kernel(&kernels::LAYERNORM, &[])?;
    plan.dispatch(&pipeline, &params, &[&x.t.buffer, &ln.gamma.buffer, beta, &y.t.buffer], groups_1d(ctx, rows.div_ceil(64) as u32));
    Ok(())
}
