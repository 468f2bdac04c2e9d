//! The GPU row-vector kernel (`shaders/matmul_gpu_gemv.wgsl`): one subgroup per 4 columns, lanes
//! splitting K, `subgroupAdd`; taller products in blocks of 32 rows. Its `LSTM` variants step the
//! cell in the epilogue.

use super::{cpu_rows, dispatch_rows, kernel, MatmulKey, Product, GEMV_MAX_ROWS};
use crate::error::Result;
use crate::gpu::{GpuContext, PlanBuilder};

/// Needs subgroups.
pub(super) fn supports(ctx: &GpuContext) -> bool {
    ctx.features.contains(wgpu::Features::SUBGROUP)
}

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let ctx = plan.ctx();
    // 4 columns per subgroup, 64 / S subgroups per workgroup: enough workgroups for the largest
    // subgroup size S the adapter may use.
    let per_group = (64 / ctx.info.subgroup_max_size.max(1) as usize).max(1);
    let groups = p.lin.n().div_ceil(4).div_ceil(per_group);
    let bulk = p.m / GEMV_MAX_ROWS * GEMV_MAX_ROWS;
    for (start, rows, tile) in [(0, bulk, GEMV_MAX_ROWS), (bulk, p.m - bulk, cpu_rows(p.m - bulk))] {
        if rows == 0 {
            continue;
        }
        let pipeline = kernel(ctx, key, &[("ROWS", tile as f64)])?;
        dispatch_rows(plan, &pipeline, &p.params, &p.bindings, start, rows, tile, groups)?;
    }
    Ok(())
}
