//! Cooperative 16x16x16 matrices with f16 operands and f32 sums
//! (`shaders/matmul_gpu_coop16.wgsl`, unproven until `scripts/gpu-check.sh` runs it on a GPU
//! that lists the shape: no adapter here has it): 64x64 output tiles, one subgroup per
//! workgroup. x and the weights are rounded to f16 when staged, f32 weights too.

use super::{dispatch_rows, kernel, Linear, MatmulKey, Product};
use crate::error::Result;
use crate::gpu::{GpuContext, PlanBuilder};

/// Output tile: 64 x 64 (one weight panel wide).
const TILE: usize = 64;

/// Workgroup memory the kernel declares: x and w as f16 (2 x 1024 halves), the 64x64 f32 results.
const WORKGROUP_BYTES: u32 = 2 * 1024 * 2 + 4096 * 4;

/// Panel weights on a device with SHADER_F16 and 16x16x16 f16/f32 cooperative matrices
/// ([`GpuContext::has_cooperative_f16_16x16`]) and room for the kernel's workgroup memory.
pub(super) fn supports(ctx: &GpuContext, lin: &Linear) -> bool {
    lin.has_panels() && ctx.has_cooperative_f16_16x16() && ctx.limits.max_compute_workgroup_storage_size >= WORKGROUP_BYTES
}

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let ctx = plan.ctx();
    let pipeline = kernel(ctx, key, &[("WG", ctx.info.subgroup_max_size.max(1) as f64)])?;
    dispatch_rows(plan, &pipeline, &p.params, &p.bindings, 0, p.m, TILE, p.lin.n().div_ceil(TILE))
}
