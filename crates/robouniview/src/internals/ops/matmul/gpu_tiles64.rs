//! 64x64 workgroup-memory tiles (`shaders/matmul_gpu.wgsl`): any shape, offset, stride and weight
//! layout; the fallback of every other kernel.

use super::{dispatch_rows, kernel, MatmulKey, Product, PANEL};
use crate::error::Result;
use crate::gpu::PlanBuilder;

/// Output tile: 64 x 64 (one panel).
const TILE: usize = 64;
const _: () = assert!(TILE == PANEL);

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let pipeline = kernel(plan.ctx(), key, &[])?;
    dispatch_rows(plan, &pipeline, &p.params, &p.bindings, 0, p.m, TILE, p.lin.n().div_ceil(TILE))
}
