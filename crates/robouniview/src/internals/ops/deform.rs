//! Multi-scale deformable attention sampling (docs/model.md §4), after the offset / logit projections.

use super::params::DeformParams;
use super::{groups_for, product, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{kernels, GpuTensor, PlanBuilder};

#[derive(Debug, Clone, Copy)]
pub struct DeformShape {
    pub queries: usize,
    pub heads: usize,
    pub levels: usize,
    pub points: usize,
    /// Value maps: level l reads map l % cams.
    pub cams: usize,
    /// Each value map is grid x grid.
    pub grid: usize,
}

/// `o[q] = sum_{l,p} softmax(logits)[q,h,l,p] * sample(value, ref[q,l] + offset[q,h,l,p] / grid)`.
pub fn ms_deform_attn(
    plan: &mut PlanBuilder,
    s: &DeformShape,
    value: &GpuTensor,
    offsets: &GpuTensor,
    logits: &GpuTensor,
    ref_pts: &GpuTensor,
    o: &GpuTensor,
) -> Result<()> {
    let width = value.cols();
    let lp = s.levels.saturating_mul(s.points);
    let ok = s.heads > 0
        && width.is_multiple_of(4 * s.heads)
        && product(&[s.cams, s.grid, s.grid]) == Some(value.rows())
        && product(&[s.queries, s.heads, lp, 2]) == Some(offsets.numel())
        && product(&[s.queries, s.heads, lp]) == Some(logits.numel())
        && product(&[s.queries, s.levels, 2]) == Some(ref_pts.numel())
        && product(&[s.queries, width]) == Some(o.numel())
        && s.cams > 0;
    if !ok {
        return Err(Error::shape(
            "ms_deform_attn",
            format!(
                "{s:?}: value {:?}, offsets {:?}, logits {:?}, ref {:?}, out {:?}",
                value.shape, offsets.shape, logits.shape, ref_pts.shape, o.shape
            ),
        ));
    }
    let ctx = plan.ctx();
    let u = |what, v| u32_of("ms_deform_attn", what, v);
    let params = DeformParams {
        queries: u("queries", s.queries)?,
        heads: u("heads", s.heads)?,
        head_dim: u("head_dim", width / s.heads)?,
        levels: u("levels", s.levels)?,
        points: u("points", s.points)?,
        cams: u("cams", s.cams)?,
        grid: u("grid", s.grid)?,
        value_rows_per_cam: u("grid * grid", s.grid * s.grid)?,
    };
    let p = ctx.kernel(&kernels::MS_DEFORM_ATTN, &[])?;
    let n = s.queries * width / 4;
    plan.dispatch(
        &p,
        &params,
        &[&value.buffer, &offsets.buffer, &logits.buffer, &ref_pts.buffer, &o.buffer],
        groups_for("ms_deform_attn", ctx, n)?,
    );
    Ok(())
}
