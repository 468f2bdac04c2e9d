//! 3-D volume kernels of the occupancy decoder (`shaders/conv3d.wgsl`, `max_pool3d.wgsl`,
//! `upsample_trilinear.wgsl`, `transpose.wgsl`). A volume is one [c, d, h, w] tensor, row-major
//! (PyTorch's NCDHW with N = 1).

use super::params::{Conv3dParams, MaxPool3dParams, TransposeParams, UpsampleTrilinearParams};
use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuContext, GpuTensor, PlanBuilder};

/// Output channels per invocation of the conv kernel; weights are padded to a multiple.
pub const CONV_COUT_BLOCK: usize = 8;

/// A BatchNorm in eval mode: y = (x - mean) / sqrt(var + eps) * weight + bias.
pub struct BatchNorm<'a> {
    pub weight: &'a [f32],
    pub bias: &'a [f32],
    pub running_mean: &'a [f32],
    pub running_var: &'a [f32],
    pub eps: f64,
}

/// A bias-free Conv3d (stride 1, padding k / 2) with an optional BatchNorm folded in, laid out
/// for the kernel: weights `[cin * k^3, cout_pad]`, bias `[cout_pad]`.
pub struct Conv3d {
    pub name: String,
    pub cin: usize,
    pub cout: usize,
    pub k: usize,
    weight: GpuTensor,
    bias: GpuTensor,
}

/// Fold a BatchNorm into a bias-free conv's weights (PyTorch layout [cout, cin, ...]), in f64:
/// w' = w * g, b' = beta - mean * g with g = weight / sqrt(var + eps).
pub fn fold_batchnorm(weight: &[f32], cout: usize, bn: Option<&BatchNorm>) -> Result<(Vec<f32>, Vec<f32>)> {
    let per = weight.len() / cout.max(1);
    if cout == 0 || per * cout != weight.len() {
        return Err(Error::shape("fold_batchnorm", format!("{} weights for {cout} output channels", weight.len())));
    }
    let Some(bn) = bn else { return Ok((weight.to_vec(), vec![0.0; cout])) };
    if [bn.weight.len(), bn.bias.len(), bn.running_mean.len(), bn.running_var.len()] != [cout; 4] {
        return Err(Error::shape("fold_batchnorm", format!("BatchNorm parameters are not all of length {cout}")));
    }
    let mut w = Vec::with_capacity(weight.len());
    let mut b = Vec::with_capacity(cout);
    for co in 0..cout {
        let var = bn.running_var[co] as f64 + bn.eps;
        if !(var > 0.0) {
            return Err(Error::BadInput {
                what: "BatchNorm running_var".into(),
                message: format!("channel {co}: var + eps = {var} is not positive"),
            });
        }
        let g = bn.weight[co] as f64 / var.sqrt();
        w.extend(weight[co * per..(co + 1) * per].iter().map(|&v| (v as f64 * g) as f32));
        b.push((bn.bias[co] as f64 - bn.running_mean[co] as f64 * g) as f32);
    }
    Ok((w, b))
}

impl Conv3d {
    /// From PyTorch's weight [cout, cin, k, k, k] (a Conv2d 1x1's [cout, cin, 1, 1] is k = 1) and
    /// an optional BatchNorm to fold in.
    pub fn upload(ctx: &GpuContext, name: &str, cout: usize, cin: usize, k: usize, weight: &[f32], bn: Option<&BatchNorm>) -> Result<Self> {
        if !(k == 1 || k == 3) || weight.len() != cout * cin * k * k * k {
            return Err(Error::shape(
                "conv3d",
                format!("{name}: {} weights for [{cout}, {cin}, {k}, {k}, {k}] (k must be 1 or 3)", weight.len()),
            ));
        }
        let (w, b) = fold_batchnorm(weight, cout, bn)?;
        let taps = cin * k * k * k;
        let cout_pad = cout.next_multiple_of(CONV_COUT_BLOCK);
        let mut wt = vec![0f32; taps * cout_pad];
        for co in 0..cout {
            for t in 0..taps {
                wt[t * cout_pad + co] = w[co * taps + t];
            }
        }
        let mut bias = b;
        bias.resize(cout_pad, 0.0);
        Ok(Self {
            name: name.to_string(),
            cin,
            cout,
            k,
            weight: ctx.upload(&format!("{name}.weight"), &[taps, cout_pad], &wt)?,
            bias: ctx.upload(&format!("{name}.bias"), &[cout_pad], &bias)?,
        })
    }

    pub fn cout_pad(&self) -> usize {
        self.bias.numel()
    }
}

fn volume(t: &GpuTensor, op: &'static str) -> Result<[usize; 4]> {
    match t.shape[..] {
        [c, d, h, w] if c * d * h * w > 0 => Ok([c, d, h, w]),
        _ => Err(Error::shape(op, format!("expected a non-empty [c, d, h, w] volume, found {:?}", t.shape))),
    }
}

/// y = conv(x) + bias, then ReLU if `relu`, then + `residual` (same shape as y) if given.
pub fn conv3d(plan: &mut PlanBuilder, x: &GpuTensor, conv: &Conv3d, relu: bool, residual: Option<&GpuTensor>, y: &GpuTensor) -> Result<()> {
    let [cin, d, h, w] = volume(x, "conv3d")?;
    let out = volume(y, "conv3d")?;
    if cin != conv.cin || out != [conv.cout, d, h, w] || residual.is_some_and(|r| r.shape != y.shape) {
        return Err(Error::shape(
            "conv3d",
            format!(
                "{}: [{}, {}] on {:?} -> {:?} (residual {:?})",
                conv.name,
                conv.cout,
                conv.cin,
                x.shape,
                y.shape,
                residual.map(|r| r.shape.clone())
            ),
        ));
    }
    let ctx = plan.ctx();
    let kernel = ctx.kernel(&kernels::CONV3D, &[("K", conv.k as f64)])?;
    let flags = u32::from(relu) | (u32::from(residual.is_some()) << 1);
    let params = Conv3dParams {
        cin: cin as u32,
        cout: conv.cout as u32,
        cout_pad: conv.cout_pad() as u32,
        d: d as u32,
        h: h as u32,
        w: w as u32,
        k: conv.k as u32,
        flags,
    };
    let n = conv.cout_pad() / CONV_COUT_BLOCK * d * h * w.div_ceil(4);
    let res = residual.unwrap_or(&conv.bias);
    plan.dispatch(
        &kernel,
        &params,
        &[&x.buffer, &conv.weight.buffer, &conv.bias.buffer, &res.buffer, &y.buffer],
        groups_1d(ctx, n.div_ceil(64) as u32),
    );
    Ok(())
}

/// MaxPool3d(2, stride 2): y [c, d/2, h/2, w/2].
pub fn max_pool3d(plan: &mut PlanBuilder, x: &GpuTensor, y: &GpuTensor) -> Result<()> {
    let [c, d, h, w] = volume(x, "max_pool3d")?;
    let o = [c, d / 2, h / 2, w / 2];
    if y.shape != o || o.contains(&0) {
        return Err(Error::shape("max_pool3d", format!("{:?} -> {:?} (expected {o:?})", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let kernel = ctx.kernel(&kernels::MAX_POOL3D, &[])?;
    let params =
        MaxPool3dParams { c: c as u32, d: d as u32, h: h as u32, w: w as u32, od: o[1] as u32, oh: o[2] as u32, ow: o[3] as u32, _p0: 0 };
    plan.dispatch(&kernel, &params, &[&x.buffer, &y.buffer], groups_1d(ctx, y.numel().div_ceil(64) as u32));
    Ok(())
}

/// Trilinear x2, align_corners=True: y [c, 2d, 2h, 2w], plus `skip` (same shape as y) if given.
pub fn upsample_trilinear2x(plan: &mut PlanBuilder, x: &GpuTensor, skip: Option<&GpuTensor>, y: &GpuTensor) -> Result<()> {
    let [c, d, h, w] = volume(x, "upsample_trilinear2x")?;
    let o = [c, 2 * d, 2 * h, 2 * w];
    if y.shape != o || skip.is_some_and(|s| s.shape != o) {
        return Err(Error::shape(
            "upsample_trilinear2x",
            format!("{:?} -> {:?} (expected {o:?}; skip {:?})", x.shape, y.shape, skip.map(|s| s.shape.clone())),
        ));
    }
    let ctx = plan.ctx();
    let kernel = ctx.kernel(&kernels::UPSAMPLE_TRILINEAR, &[])?;
    let params = UpsampleTrilinearParams {
        c: c as u32,
        d: d as u32,
        h: h as u32,
        w: w as u32,
        od: o[1] as u32,
        oh: o[2] as u32,
        ow: o[3] as u32,
        flags: u32::from(skip.is_some()),
    };
    let s = skip.unwrap_or(x);
    plan.dispatch(&kernel, &params, &[&x.buffer, &s.buffer, &y.buffer], groups_1d(ctx, y.numel().div_ceil(64) as u32));
    Ok(())
}

/// y = x^T for x viewed as [rows, cols] (y's element count must match).
pub fn transpose(plan: &mut PlanBuilder, x: &GpuTensor, rows: usize, cols: usize, y: &GpuTensor) -> Result<()> {
    if rows * cols == 0 || x.numel() != rows * cols || y.numel() != rows * cols {
        return Err(Error::shape("transpose", format!("{:?} as [{rows}, {cols}] -> {:?}", x.shape, y.shape)));
    }
    let ctx = plan.ctx();
    let kernel = ctx.kernel(&kernels::TRANSPOSE, &[])?;
    plan.dispatch(
        &kernel,
        &TransposeParams { rows: rows as u32, cols: cols as u32, _p0: 0, _p1: 0 },
        &[&x.buffer, &y.buffer],
        groups_1d(ctx, (rows * cols).div_ceil(64) as u32),
    );
    Ok(())
}
