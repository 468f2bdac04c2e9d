//! cosFormer bidirectional linear attention (SPEC §4), after the q/k (ReLU) and v projections.

use crate::error::{Error, Result};
use crate::gpu::{groups_1d, kernels, GpuContext, GpuTensor, PlanBuilder};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    seq: u32,
    heads: u32,
    head_dim: u32,
    m: f32,
}

/// The re-weighting table `[sin(pi (i+1) / 2m) for i < m, then cos(...)]`, m = seq, computed in
/// f32 in the reference's order ((i+1) * pi/2 / m).
pub fn trig_table(ctx: &GpuContext, seq: usize) -> Result<GpuTensor> {
    let ang: Vec<f32> = (0..seq).map(|i| (i + 1) as f32 * std::f32::consts::FRAC_PI_2 / seq as f32).collect();
    let mut t: Vec<f32> = ang.iter().map(|a| a.sin()).collect();
    t.extend(ang.iter().map(|a| a.cos()));
    ctx.upload("cosformer.trig", &[2, seq], &t)
}

/// Scratch for the per-head key-value summary `[heads, 2*hd, hd+1]`.
pub fn kv_scratch(ctx: &GpuContext, heads: usize, head_dim: usize) -> Result<GpuTensor> {
    ctx.tensor("cosformer.kv", &[heads, 2 * head_dim, head_dim + 1])
}

/// `o = cosformer(q, k, v)` over `seq` positions with m = seq (the sin/cos re-weighting).
#[allow(clippy::too_many_arguments)]
pub fn cosformer(plan: &mut PlanBuilder, q: &GpuTensor, k: &GpuTensor, v: &GpuTensor, trig: &GpuTensor, kv: &GpuTensor, o: &GpuTensor, heads: usize) -> Result<()> {
    let (seq, width) = (q.rows(), q.cols());
    if heads == 0 || width % heads != 0 || k.shape != q.shape || v.shape != q.shape || o.shape != q.shape {
        return Err(Error::Gpu(format!("cosformer: q {:?}, k {:?}, v {:?}, o {:?}, heads {heads}", q.shape, k.shape, v.shape, o.shape)));
    }
    let hd = width / heads;
    if trig.numel() != 2 * seq {
        return Err(Error::Gpu(format!("cosformer: trig table {:?} for {seq} positions", trig.shape)));
    }
    if kv.numel() != heads * 2 * hd * (hd + 1) {
        return Err(Error::Gpu(format!("cosformer: kv scratch {:?} for {heads} heads of {hd}", kv.shape)));
    }
    let ctx = plan.ctx();
    let params = Params { seq: seq as u32, heads: heads as u32, head_dim: hd as u32, m: seq as f32 };
    let p1 = ctx.kernel(&kernels::COSFORMER_KV, &[])?;
    plan.dispatch(&p1, &params, &[&k.buffer, &v.buffer, &trig.buffer, &kv.buffer], groups_1d(ctx, kv.numel().div_ceil(64) as u32));
    let p2 = ctx.kernel(&kernels::COSFORMER_OUT, &[])?;
    plan.dispatch(&p2, &params, &[&q.buffer, &kv.buffer, &trig.buffer, &o.buffer], groups_1d(ctx, o.numel().div_ceil(64) as u32));
    Ok(())
}
