//! The CPU family's tiles (`shaders/matmul_cpu.wgsl`, 8 columns per lane, up to 32 rows a
//! workgroup; lavapipe): register tiles, no workgroup memory, no barriers. The `_xtex` variants
//! read x from a texture that a copy fills just before the dispatch. The row-vector kernel
//! (`cpu_gemv`) is the same template with 16 columns per lane and shares [`record_blocks`].

use super::{cpu_kernels_run_on, cpu_rows, dispatch_rows, kernel, storage_texture_readable, MatView, MatmulKey, Product, RowClass};
use super::{Linear, WeightLayout};
use crate::error::Result;
use crate::gpu::{Binding, GpuContext, PlanBuilder};
use crate::ops::params::TEXTURE_WIDTH;

/// Rows of a `matmul_cpu.wgsl` workgroup: up to 32.
const ROWS: usize = 32;
/// Products of at most this many weights (256 KiB as f32) run in blocks of 8 rows, every block
/// with the 8-row text at ROWS 8, the last one padded (the kernel never stores rows past M),
/// where the CPU family is asked for (`MatmulVariant::Cpu`, what the models record); a forced
/// `CpuTiles` or `CpuGemv` keeps its exact blocks, so the kernel tests reach every row class.
/// On lavapipe a pipeline's compile grows with the square of its accumulators: the first dispatch
/// of a 32-row row-vector pipeline took 13-24 s of LLVM on an empty shader cache, an 8-row one
/// 0.7-1 s, and every exact ROWS is a pipeline of its own (the decoder's prompt lengths 1..32 were
/// 20). For weights this small the block's extra reads hit the cache and a padded block's extra
/// rows cost at most 7 x 2^16 multiply-adds (tens of microseconds), so one pipeline per key serves
/// every row count. Larger products keep 32-row blocks and exact remainders, where the arithmetic
/// of padded rows and the reloads of smaller blocks would cost every step more than the compile.
pub(super) const SMALL_WEIGHTS: usize = 1 << 16;

/// Columns of a workgroup: 8 lanes x 8 (one panel).
pub(super) const COLS: usize = 64;

/// Whether the CPU kernels can run this product. They read x and w as vec4<u64> (8 floats), so
/// every x value must lie in a whole 32-byte element of its buffer, and `[K, N]` row weights
/// need N % 8 == 0 (w rows then start on 8-float boundaries; panels are padded to 64 columns,
/// and stores check each column). They hand x values between the 8 lanes of a workgroup with
/// subgroup broadcasts, so the adapter must have subgroups of at least 8.
pub(super) fn supports(ctx: &GpuContext, x: &MatView, m: usize, lin: &Linear) -> bool {
    let x_end = (x.offset + (m - 1) * x.ld + lin.k()) as u64 * 4;
    let n_ok = lin.n().is_multiple_of(8) || lin.texture.is_some() || lin.has_panels();
    cpu_kernels_run_on(ctx) && n_ok && x_end <= x.t.buffer.size() / 32 * 32
}

/// Texels of x that the `_xtex` variants copy: its floats from the product's first element to the
/// end of its last row, 4 a texel.
fn x_texels(x: &MatView, m: usize, k: usize) -> usize {
    ((m - 1) * x.ld + k).div_ceil(4)
}

/// Whether the `_xtex` variants can run this product (given [`supports`]): a variant exists for
/// how the weight is held (a texture, or f16 panels in a buffer), x rows start on 8-float
/// boundaries (so a row's 8 values are two whole texels, and the copy starts on a texel), x fits
/// one texture of [`TEXTURE_WIDTH`] texels a row, and the adapter reads rgba32float storage
/// textures. The copy reads at most to the next 16-byte boundary past x's last float, which
/// `supports` keeps inside the buffer.
pub(super) fn x_texture_supports(ctx: &GpuContext, x: &MatView, m: usize, lin: &Linear) -> bool {
    let layout = lin.texture.is_some() || lin.buffer_layout() == Some(WeightLayout::F16Panels);
    let aligned = x.offset.is_multiple_of(8) && x.ld.is_multiple_of(8);
    let max = ctx.limits.max_texture_dimension_2d as usize;
    let rows = x_texels(x, m, lin.k()).div_ceil(TEXTURE_WIDTH as usize);
    layout && aligned && TEXTURE_WIDTH as usize <= max && rows <= max && storage_texture_readable(ctx, wgpu::TextureFormat::Rgba32Float)
}

pub(super) fn record(plan: &mut PlanBuilder, mut p: Product, key: MatmulKey) -> Result<()> {
    let ctx = plan.ctx();
    if key.x_texture {
        // x's floats from its first element on, copied into the context's x texture.
        let texels = x_texels(&p.x, p.m, p.lin.k());
        let (texture, view) = ctx.matmul_x_texture(TEXTURE_WIDTH, texels.div_ceil(TEXTURE_WIDTH as usize) as u32)?;
        plan.copy_to_texture(&p.x.t.buffer, p.x.offset as u64 * 4, texels as u32, &texture);
        p.params.x_offset = 0;
        p.bindings[0] = Binding::Texture(view);
    }
    record_blocks(plan, p, key, COLS)
}

/// Blocks of 32 rows, then the remainder with its own ROWS (`cpu_rows`; 257 rows: 8 x 32 + 1),
/// each with the text of its row class; a small product ([`SMALL_WEIGHTS`]) in blocks of 8 rows,
/// all with the 8-row text at ROWS 8. Each ROWS is a pipeline of its own, compiled on
/// first use (at load). Binds the weight's texture where the key reads one.
pub(super) fn record_blocks(plan: &mut PlanBuilder, mut p: Product, key: MatmulKey, cols: usize) -> Result<()> {
    let ctx = plan.ctx();
    if let (WeightLayout::F32Texture | WeightLayout::F16Texture, Some((t, _))) = (key.weights, &p.lin.texture) {
        p.bindings[1] = Binding::Texture(t.clone());
    }
    // A small product's one pipeline takes any x alignment and any K (the general text computes
    // the same values: an aligned row is shifted by 0, a tail of no values is skipped).
    let x_aligned = !p.eight_row_blocks && p.x.offset.is_multiple_of(8) && p.x.ld.is_multiple_of(8);
    let k_tail = if !p.eight_row_blocks && p.lin.k().is_multiple_of(8) { 0.0 } else { 1.0 };
    let bulk = if p.eight_row_blocks { 0 } else { p.m / ROWS * ROWS };
    let rest = if p.eight_row_blocks { 8 } else { cpu_rows(p.m - bulk) };
    for (start, rows, tile) in [(0, bulk, ROWS), (bulk, p.m - bulk, rest)] {
        if rows == 0 {
            continue;
        }
        let consts = [("ROWS", tile as f64), ("X_ALIGNED", if x_aligned { 1.0 } else { 0.0 }), ("K_TAIL", k_tail)];
        let pipeline = kernel(ctx, MatmulKey { rows: RowClass::holding(tile), ..key }, &consts)?;
        dispatch_rows(plan, &pipeline, &p.params, &p.bindings, start, rows, tile, p.lin.n().div_ceil(cols))?;
    }
    Ok(())
}
