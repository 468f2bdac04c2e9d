//! Small memory-bound kernels: residual add, patch im2col, ViT token assembly.

use super::params::{AddParams, CopyParams, LstmCellParams, MaxRowsParams, PatchifyParams, ScaleRowsParams, VitEmbedParams};
use super::{fits, groups_for, product, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{kernels, GpuTensor, PlanBuilder};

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
    if b_len == 0
        || !n.is_multiple_of(b_len)
        || !fits(a_offset, n, a.numel())
        || !fits(b_offset, b_len, b.numel())
        || !fits(y_offset, n, y.numel())
    {
        return Err(Error::shape(
            "add",
            format!("{n} values of {:?}@{a_offset} + {b_len} of {:?}@{b_offset} -> {:?}@{y_offset}", a.shape, b.shape, y.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::ADD, &[])?;
    let u = |what, v| u32_of("add", what, v);
    let params = AddParams {
        n: u("n", n)?,
        b_len: u("b_len", b_len)?,
        a_offset: u("a_offset", a_offset)?,
        b_offset: u("b_offset", b_offset)?,
        y_offset: u("y_offset", y_offset)?,
        ..Default::default()
    };
    plan.dispatch(&p, &params, &[&a.buffer, &b.buffer, &y.buffer], groups_for("add", ctx, n)?);
    Ok(())
}

/// `y[yo..yo+n] = x[xo..xo+n]`.
pub fn copy(plan: &mut PlanBuilder, x: &GpuTensor, x_offset: usize, y: &GpuTensor, y_offset: usize, n: usize) -> Result<()> {
    if !fits(x_offset, n, x.numel()) || !fits(y_offset, n, y.numel()) {
        return Err(Error::shape("copy", format!("{n} values of {:?}@{x_offset} -> {:?}@{y_offset}", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::COPY, &[])?;
    let u = |what, v| u32_of("copy", what, v);
    let params = CopyParams { n: u("n", n)?, x_offset: u("x_offset", x_offset)?, y_offset: u("y_offset", y_offset)?, _p: 0 };
    plan.dispatch(&p, &params, &[&x.buffer, &y.buffer], groups_for("copy", ctx, n)?);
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
    let params = ScaleRowsParams {
        rows: u32_of("scale_rows", "rows", rows)?,
        cols: u32_of("scale_rows", "cols", x.numel() / rows)?,
        ..Default::default()
    };
    plan.dispatch(&p, &params, &[&x.buffer, &d.buffer, &y.buffer], groups_for("scale_rows", ctx, x.numel())?);
    Ok(())
}

/// im2col of `img` `[batch, 3, size, size]` into `cols` `[batch*grid*grid, 3*patch*patch]`.
pub fn patchify(plan: &mut PlanBuilder, img: &GpuTensor, batch: usize, size: usize, patch: usize, cols: &GpuTensor) -> Result<()> {
    let grid = size.checked_div(patch).unwrap_or(0);
    if grid == 0
        || product(&[batch, 3, size, size]) != Some(img.numel())
        || product(&[batch, grid, grid, 3, patch, patch]) != Some(cols.numel())
        || grid * patch != size
    {
        return Err(Error::shape("patchify", format!("{:?} -> {:?} with patch {patch}", img.shape, cols.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::PATCHIFY, &[])?;
    let u = |what, v| u32_of("patchify", what, v);
    plan.dispatch(
        &p,
        &PatchifyParams { batch: u("batch", batch)?, size: u("size", size)?, psize: u("patch", patch)?, grid: u("grid", grid)? },
        &[&img.buffer, &cols.buffer],
        groups_for("patchify", ctx, cols.numel())?,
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
    let tokens = patches.numel() / batch.saturating_mul(width).max(1);
    if product(&[batch, tokens, width]) != Some(patches.numel())
        || product(&[tokens + 1, width]) != Some(pos.numel())
        || product(&[batch, tokens + 1, width]) != Some(out.numel())
    {
        return Err(Error::shape(
            "vit_embed",
            format!("patches {:?}, cls {:?}, pos {:?} -> {:?}", patches.shape, cls.shape, pos.shape, out.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::VIT_EMBED, &[])?;
    let u = |what, v| u32_of("vit_embed", what, v);
    plan.dispatch(
        &p,
        &VitEmbedParams { batch: u("batch", batch)?, tokens: u("tokens", tokens)?, width: u("width", width)?, _p: 0 },
        &[&patches.buffer, &cls.buffer, &pos.buffer, &out.buffer],
        groups_for("vit_embed", ctx, out.numel())?,
    );
    Ok(())
}

/// `y[c] = max_r x[r, c]` over the first `rows` rows.
pub fn max_rows(plan: &mut PlanBuilder, x: &GpuTensor, rows: usize, y: &GpuTensor) -> Result<()> {
    let cols = y.numel();
    if rows == 0 || product(&[rows, cols]).is_none_or(|n| n > x.numel()) || x.cols() != cols {
        return Err(Error::shape("max_rows", format!("{rows} rows of {:?} -> {:?}", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::MAX_ROWS, &[])?;
    plan.dispatch(
        &p,
        &MaxRowsParams { rows: u32_of("max_rows", "rows", rows)?, cols: u32_of("max_rows", "cols", cols)?, ..Default::default() },
        &[&x.buffer, &y.buffer],
        groups_for("max_rows", ctx, cols)?,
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
    if !fits(gates_offset, hidden.saturating_mul(4), gates.numel()) || !fits(h_offset, hidden, h.numel()) {
        return Err(Error::shape(
            "lstm_cell",
            format!("gates {:?}@{gates_offset}, c {:?}, h {:?}@{h_offset}", gates.shape, c.shape, h.shape),
        ));
    }
    let ctx = plan.ctx();
    let p = ctx.kernel(&kernels::LSTM_CELL, &[])?;
    let u = |what, v| u32_of("lstm_cell", what, v);
    let hidden = u("hidden", hidden)?;
    let params = LstmCellParams {
        hidden,
        gates_offset: u("gates_offset", gates_offset)?,
        h_offset: u("h_offset", h_offset)?,
        flags: u32::from(zero_state),
    };
    plan.dispatch(&p, &params, &[&gates.buffer, &c.buffer, &h.buffer], [hidden.div_ceil(64), 1, 1]);
    Ok(())
}
