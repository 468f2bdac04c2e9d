//! Small memory-bound kernels: residual add, patch im2col, ViT token assembly.

use super::params::{AddParams, CopyParams, LstmCellParams, MaxRowsParams, PatchifyParams, ScaleRowsParams, VitEmbedParams};
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuTensor, PlanBuilder};

/// `y = a + b`, where `b` is either as long as `a` or one row broadcast over `a`'s rows.
pub fn add(plan: &mut PlanBuilder, a: &GpuTensor, b: &GpuTensor, y: &GpuTensor) -> Result<()> {
    add_slices(plan, a, 0, b, 0, b.numel(), y, 0, a.numel())
}

/// `y[yo..yo+n] = a[ao..ao+n] + b[bo + i % b_len]`: adds over slices of bigger buffers.
#[allow(clippy::too_many_arguments)]
pub fn add_slices(
    plan: &mut PlanBuilder,
    a: &GpuTensor,
    a_offset: usize,
    b: &GpuTensor,
    b_offset: usize,
    b_len: usize,
    y: &GpuTensor,
    y_offset: usize,
    n: usize,
) -> Result<()> {
    if b_len == 0 || !n.is_multiple_of(b_len) || a_offset + n > a.numel() || b_offset + b_len > b.numel() || y_offset + n > y.numel() {
        return Err(Error::shape(
            "add",
            format!("{n} values of {:?}@{a_offset} + {b_len} of {:?}@{b_offset} -> {:?}@{y_offset}", a.shape, b.shape, y.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::ADD, &[])?;
    let params = AddParams {
        n: n as u32,
        b_len: b_len as u32,
        a_offset: a_offset as u32,
        b_offset: b_offset as u32,
        y_offset: y_offset as u32,
        ..Default::default()
    };
    plan.dispatch(&p, &params, &[&a.buffer, &b.buffer, &y.buffer], groups_1d(ctx, n.div_ceil(64) as u32));
    Ok(())
}

/// `y[yo..yo+n] = x[xo..xo+n]`.
pub fn copy(plan: &mut PlanBuilder, x: &GpuTensor, x_offset: usize, y: &GpuTensor, y_offset: usize, n: usize) -> Result<()> {
    if x_offset + n > x.numel() || y_offset + n > y.numel() {
        return Err(Error::shape("copy", format!("{n} values of {:?}@{x_offset} -> {:?}@{y_offset}", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::COPY, &[])?;
    let params = CopyParams { n: n as u32, x_offset: x_offset as u32, y_offset: y_offset as u32, _p: 0 };
    plan.dispatch(&p, &params, &[&x.buffer, &y.buffer], groups_1d(ctx, n.div_ceil(64) as u32));
    Ok(())
}

/// `y[r, :] = x[r, :] / d[r]`.
pub fn scale_rows(plan: &mut PlanBuilder, x: &GpuTensor, d: &GpuTensor, y: &GpuTensor) -> Result<()> {
    let rows = d.numel();
    if rows == 0 || !x.numel().is_multiple_of(rows) || y.numel() != x.numel() {
        return Err(Error::shape("scale_rows", format!("{:?} / {:?} -> {:?}", x.shape, d.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::SCALE_ROWS, &[])?;
    let params = ScaleRowsParams { rows: rows as u32, cols: (x.numel() / rows) as u32, ..Default::default() };
    plan.dispatch(&p, &params, &[&x.buffer, &d.buffer, &y.buffer], groups_1d(ctx, x.numel().div_ceil(64) as u32));
    Ok(())
}

/// im2col of `img` `[batch, 3, size, size]` into `cols` `[batch*grid*grid, 3*patch*patch]`.
pub fn patchify(plan: &mut PlanBuilder, img: &GpuTensor, batch: usize, size: usize, patch: usize, cols: &GpuTensor) -> Result<()> {
    let grid = size / patch;
    if img.numel() != batch * 3 * size * size || cols.numel() != batch * grid * grid * 3 * patch * patch || grid * patch != size {
        return Err(Error::shape("patchify", format!("{:?} -> {:?} with patch {patch}", img.shape, cols.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::PATCHIFY, &[])?;
    let n = cols.numel();
    plan.dispatch(
        &p,
        &PatchifyParams { batch: batch as u32, size: size as u32, psize: patch as u32, grid: grid as u32 },
        &[&img.buffer, &cols.buffer],
        groups_1d(ctx, n.div_ceil(64) as u32),
    );
    Ok(())
}

/// ViT input sequence: class token + patches, plus positional embedding.
pub fn vit_embed(
    plan: &mut PlanBuilder,
    patches: &GpuTensor,
    cls: &GpuTensor,
    pos: &GpuTensor,
    batch: usize,
    out: &GpuTensor,
) -> Result<()> {
    let width = cls.numel();
    let tokens = patches.numel() / (batch * width).max(1);
    if patches.numel() != batch * tokens * width || pos.numel() != (tokens + 1) * width || out.numel() != batch * (tokens + 1) * width {
        return Err(Error::shape(
            "vit_embed",
            format!("patches {:?}, cls {:?}, pos {:?} -> {:?}", patches.shape, cls.shape, pos.shape, out.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::VIT_EMBED, &[])?;
    plan.dispatch(
        &p,
        &VitEmbedParams { batch: batch as u32, tokens: tokens as u32, width: width as u32, _p: 0 },
        &[&patches.buffer, &cls.buffer, &pos.buffer, &out.buffer],
        groups_1d(ctx, out.numel().div_ceil(64) as u32),
    );
    Ok(())
}

/// `y[c] = max_r x[r, c]` over the first `rows` rows.
pub fn max_rows(plan: &mut PlanBuilder, x: &GpuTensor, rows: usize, y: &GpuTensor) -> Result<()> {
    let cols = y.numel();
    if rows == 0 || rows * cols > x.numel() || x.cols() != cols {
        return Err(Error::shape("max_rows", format!("{rows} rows of {:?} -> {:?}", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::MAX_ROWS, &[])?;
    plan.dispatch(
        &p,
        &MaxRowsParams { rows: rows as u32, cols: cols as u32, ..Default::default() },
        &[&x.buffer, &y.buffer],
        groups_1d(ctx, cols.div_ceil(64) as u32),
    );
    Ok(())
}

/// One LSTM cell step: gates row at `gates_offset` -> `c` (in place) and `h[h_offset..]`.
pub fn lstm_cell(
    plan: &mut PlanBuilder,
    gates: &GpuTensor,
    gates_offset: usize,
    c: &GpuTensor,
    h: &GpuTensor,
    h_offset: usize,
    zero_state: bool,
) -> Result<()> {
    let hidden = c.numel();
    if gates_offset + 4 * hidden > gates.numel() || h_offset + hidden > h.numel() {
        return Err(Error::shape(
            "lstm_cell",
            format!("gates {:?}@{gates_offset}, c {:?}, h {:?}@{h_offset}", gates.shape, c.shape, h.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::LSTM_CELL, &[])?;
    let params =
        LstmCellParams { hidden: hidden as u32, gates_offset: gates_offset as u32, h_offset: h_offset as u32, flags: zero_state as u32 };
    plan.dispatch(&p, &params, &[&gates.buffer, &c.buffer, &h.buffer], [(hidden as u32).div_ceil(64), 1, 1]);
    Ok(())
}
