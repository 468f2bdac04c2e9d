//! 128x128 workgroup tiles, 8x8 per invocation, double-buffered K (`shaders/matmul_gpu_tiles.wgsl`):
//! f32 operands (`GpuTiles`), or f16 operands with f32 sums for f16 weights (`GpuTilesF16`, the
//! `shader_f16` variant). Panel weights only.

use super::{dispatch_rows, kernel, Linear, MatmulKey, Product, WeightStorage, PANEL};
use crate::error::Result;
use crate::gpu::{GpuContext, PlanBuilder};

/// Output tile: 128 x 128 (two panels).
const TILE: usize = 128;
const _: () = assert!(TILE == 2 * PANEL);

/// Panel weights (`[K, N]` rows run `gpu_tiles64`).
pub(super) fn supports(lin: &Linear) -> bool {
    lin.has_panels()
}

/// The f16-operand variant: f16 weights on a device with SHADER_F16.
pub(super) fn f16_supports(ctx: &GpuContext, lin: &Linear) -> bool {
    ctx.features.contains(wgpu::Features::SHADER_F16) && lin.storage() == WeightStorage::F16
}

pub(super) fn record(plan: &mut PlanBuilder, p: Product, key: MatmulKey) -> Result<()> {
    let pipeline = kernel(plan.ctx(), key, &[])?;
    dispatch_rows(plan, &pipeline, &p.params, &p.bindings, 0, p.m, TILE, p.lin.n().div_ceil(TILE))
}
