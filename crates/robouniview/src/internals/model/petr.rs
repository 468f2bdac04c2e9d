//! PETR 3-D position embedding of the gripper camera's tokens (docs/model.md §5), as the authors' code
//! computes it (`petr.py`): pixels u, v = 0..S-1 of an S x S camera (S = 84, fov 75 degrees,
//! identity pose: the embedding is a constant of the model) deprojected at each depth,
//! normalised by `range` into 12 channels (depth*3 + axis), resized S -> G bilinearly
//! (align_corners=False) in f64, inverse_sigmoid in f32, then `position_encoder` (1x1 conv,
//! ReLU, 1x1 conv) plus `adapt_pos3d(sine_pos)`. Computed once at load.

use super::config::PetrConfig;
use super::loader::{Gpu, Kind, LinearParts, Scope};
use super::uvformer::sine_position;
use crate::error::Result;
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::{self, Activation};

/// Two 1x1 convolutions with a ReLU between: `position_encoder` and `adapt_pos3d`.
pub(crate) struct Weights<K: Kind> {
    encoder_in: K::Linear,
    encoder_out: K::Linear,
    adapt_in: K::Linear,
    adapt_out: K::Linear,
}

/// A 1x1 convolution `leaf` (`weight` `[n, k, 1, 1]`, `bias` `[n]`): a Linear over channels.
fn conv1x1<K: Kind>(vb: &Scope<K>, leaf: &str, n: usize, k: usize) -> Result<K::Linear> {
    vb.linear_parts(
        LinearParts::new(vb.weight_spec(&format!("{leaf}.weight"), &[n, k, 1, 1])).bias(vb.bias_spec(&format!("{leaf}.bias"), n)),
    )
}

/// PETR's tensors (`petr.*`).
pub(crate) fn weights<K: Kind>(vb: &Scope<K>, c: &PetrConfig, width: usize) -> Result<Weights<K>> {
    let vb = vb.pp("petr");
    Ok(Weights {
        encoder_in: conv1x1(&vb, "position_encoder.0", c.hidden, 3 * c.depths.len())?,
        encoder_out: conv1x1(&vb, "position_encoder.2", width, c.hidden)?,
        adapt_in: conv1x1(&vb, "adapt_pos3d.0", width, width)?,
        adapt_out: conv1x1(&vb, "adapt_pos3d.2", width, width)?,
    })
}

/// PyTorch's bilinear source index (align_corners=False): (i0, i1, lambda).
fn source_index(dst: usize, in_size: usize, out_size: usize) -> (usize, usize, f64) {
    let scale = in_size as f64 / out_size as f64;
    let src = ((dst as f64 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (src.floor() as usize).min(in_size - 1);
    let i1 = (i0 + 1).min(in_size - 1);
    (i0, i1, src - i0 as f64)
}

/// The 12-channel input of `position_encoder` on the G x G token grid: `[G*G, 3*depths]`.
pub fn petr_coords(c: &PetrConfig, grid: usize) -> Vec<f32> {
    let s = c.image_size;
    let nd = c.depths.len();
    let ch = 3 * nd;
    let f = s as f64 / (2.0 * (c.fov_deg.to_radians() / 2.0).tan());
    let half = (s / 2) as f64;
    let r = &c.range;
    // The full-resolution coordinate of channel `cc` at pixel (u, v), computed where the resize
    // reads it (an S x S x 12 table would be allocated for 16 values per token). With the identity
    // pose the OpenGL deprojection (x, -y, -z) maps back to the camera's OpenCV frame:
    // X = (u - S/2) d / f, Y = (v - S/2) d / f, Z = d.
    let at_full = |cc: usize, v: usize, u: usize| {
        let (d, a) = (c.depths[cc / 3], cc % 3);
        let xyz = [(u as f64 - half) * d / f, -(-(v as f64 - half) * d / f), -(-d)];
        (xyz[a] - r[a]) / (r[a + 3] - r[a])
    };
    let mut out = vec![0f32; grid * grid * ch];
    for gy in 0..grid {
        let (y0, y1, ly) = source_index(gy, s, grid);
        for gx in 0..grid {
            let (x0, x1, lx) = source_index(gx, s, grid);
            for cc in 0..ch {
                let at = |y: usize, x: usize| at_full(cc, y, x);
                let val = (1.0 - ly) * ((1.0 - lx) * at(y0, x0) + lx * at(y0, x1)) + ly * ((1.0 - lx) * at(y1, x0) + lx * at(y1, x1));
                // inverse_sigmoid in f32: log(clamp(x, eps) / clamp(1 - x, eps)), x clamped to [0, 1].
                let x = (val as f32).clamp(0.0, 1.0);
                let eps = 1e-5f32;
                out[(gy * grid + gx) * ch + cc] = (x.max(eps) / (1.0 - x).max(eps)).ln();
            }
        }
    }
    out
}

/// Run the PETR MLPs once and return the embedding `[G*G, width]` (the weights are dropped
/// after: the embedding is all the model needs of them).
pub(crate) fn position_embedding(ctx: &GpuContext, w: Weights<Gpu>, c: &PetrConfig, width: usize, grid: usize) -> Result<GpuTensor> {
    let gg = grid * grid;
    let ch = 3 * c.depths.len();
    let coords = ctx.upload("petr.coords", &[gg, ch], &petr_coords(c, grid))?;
    let sine = ctx.upload("petr.sine", &[gg, width], &sine_position(grid, grid, width))?;
    let hidden = ctx.tensor("petr.hidden", &[gg, c.hidden])?;
    let hidden2 = ctx.tensor("petr.hidden2", &[gg, width])?;
    let pe = ctx.tensor("petr.pe", &[gg, width])?;
    let mut plan = PlanBuilder::new(ctx);
    ops::matmul(&mut plan, coords.mat(), gg, &w.encoder_in, hidden.mat(), Activation::Relu, false)?;
    ops::matmul(&mut plan, hidden.mat(), gg, &w.encoder_out, pe.mat(), Activation::None, false)?;
    ops::matmul(&mut plan, sine.mat(), gg, &w.adapt_in, hidden2.mat(), Activation::Relu, false)?;
    ops::matmul(&mut plan, hidden2.mat(), gg, &w.adapt_out, pe.mat(), Activation::None, true)?;
    plan.finish()?.run(ctx)?;
    Ok(pe)
}
