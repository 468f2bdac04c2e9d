//! One output per invocation (`shaders/matmul_naive.wgsl`): the reference kernel, any layout.

use super::{kernel, MatmulKey, Product};
use crate::error::Result;
use crate::gpu::{groups_1d, PlanBuilder};

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let ctx = plan.ctx();
    let pipeline = kernel(ctx, key, &[])?;
    let groups = groups_1d(ctx, (p.m * p.lin.n()).div_ceil(64) as u32);
    plan.dispatch_bound(&pipeline, &p.params, p.bindings, groups);
    Ok(())
}
