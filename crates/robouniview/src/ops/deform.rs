//! Multi-scale deformable attention sampling (docs/model.md §4), after the offset / logit projections.

use super::params::DeformParams;
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuTensor, PlanBuilder};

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
    let lp = s.levels * s.points;
    let ok = s.heads > 0
        && width.is_multiple_of(4 * s.heads)
        && value.rows() == s.cams * s.grid * s.grid
        && offsets.numel() == s.queries * s.heads * lp * 2
        && logits.numel() == s.queries * s.heads * lp
        && ref_pts.numel() == s.queries * s.levels * 2
        && o.numel() == s.queries * width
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
    let params = DeformParams {
        queries: s.queries as u32,
        heads: s.heads as u32,
        head_dim: (width / s.heads) as u32,
        levels: s.levels as u32,
        points: s.points as u32,
        cams: s.cams as u32,
        grid: s.grid as u32,
        value_rows_per_cam: (s.grid * s.grid) as u32,
    };
    let p = ctx.kernel(&kernels::MS_DEFORM_ATTN, &[])?;
    let n = s.queries * width / 4;
    plan.dispatch(
        &p,
        &params,
        &[&value.buffer, &offsets.buffer, &logits.buffer, &ref_pts.buffer, &o.buffer],
        groups_1d(ctx, n.div_ceil(64) as u32),
    );
    Ok(())
}
