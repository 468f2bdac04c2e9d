//! Cooperative 8x8 f32 matrices (`shaders/matmul_gpu_coop.wgsl`, unproven: no adapter here has
//! them): 32x32 output tiles, one subgroup per workgroup.

use super::{dispatch_rows, kernel, Linear, MatmulKey, Product};
use crate::error::Result;
use crate::gpu::{GpuContext, PlanBuilder};

/// Output tile: 32 x 32.
const TILE: usize = 32;

/// Panel weights on a device with 8x8x8 f32 cooperative matrices.
pub(super) fn supports(ctx: &GpuContext, lin: &Linear) -> bool {
    lin.has_panels() && ctx.has_cooperative_f32_8x8()
}

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let ctx = plan.ctx();
    let pipeline = kernel(ctx, key, &[("WG", ctx.info.subgroup_max_size.max(1) as f64)])?;
    dispatch_rows(plan, &pipeline, &p.params, &p.bindings, 0, p.m, TILE, p.lin.n().div_ceil(TILE))
}
