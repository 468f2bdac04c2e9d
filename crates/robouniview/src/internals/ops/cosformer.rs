//! cosFormer bidirectional linear attention (docs/model.md §4), after the q/k (ReLU) and v projections.
//!
//! Both of its products are matmuls, so they run on the tuned matmul kernels: per head,
//! kv = k~^T [v | 1] (the 1-column gives sum_j k~_j) and num = q~ kv, then a division by the
//! clamped denominator. The re-weighted features come from `cosformer_feats.wgsl`.

use super::matmul::{matmul, Activation, Linear, MatView};
use super::params::{CosformerFeatsParams, CosformerNormParams};
use super::{groups_for, product, u32_of};
use crate::error::{Error, Result};
use crate::gpu::{kernels, GpuContext, GpuTensor, PlanBuilder};

/// The re-weighting table `[sin(pi (i+1) / 2m) for i < m, then cos(...)]`, m = seq, computed in
/// f32 in the reference's order ((i+1) * pi/2 / m).
pub fn trig_table(ctx: &GpuContext, seq: usize) -> Result<GpuTensor> {
    let ang: Vec<f32> = (0..seq).map(|i| (i + 1) as f32 * std::f32::consts::FRAC_PI_2 / seq as f32).collect();
    let mut t: Vec<f32> = ang.iter().map(|a| a.sin()).collect();
    t.extend(ang.iter().map(|a| a.cos()));
    ctx.upload("cosformer.trig", &[2, seq], &t)
}

/// Buffers for one cosFormer of `seq` positions and `heads` heads of `head_dim`.
pub struct Cosformer {
    seq: usize,
    heads: usize,
    hd: usize,
    /// Columns of the per-head products: hd values + the sum column, rounded up to 8 (the
    /// tuned CPU matmul takes N % 8 == 0).
    pad: usize,
    trig: GpuTensor,
    qf: GpuTensor,
    kt: GpuTensor,
    /// Per head: [v_h | 1 | 0...] `[seq, pad]` and kv_h `[2hd, pad]`, which the products also
    /// read as `[K, N]` row weights (`Linear::rows`).
    vaug: Vec<GpuTensor>,
    kv: Vec<GpuTensor>,
    num: GpuTensor,
}

impl Cosformer {
    pub fn new(ctx: &GpuContext, seq: usize, heads: usize, head_dim: usize) -> Result<Self> {
        if seq == 0 || heads == 0 || head_dim == 0 {
            return Err(Error::shape("cosformer", format!("seq {seq}, heads {heads}, head_dim {head_dim}")));
        }
        let pad = (head_dim + 1).next_multiple_of(8);
        let f = 2 * head_dim;
        let mut vaug = Vec::new();
        let mut kv = Vec::new();
        for h in 0..heads {
            vaug.push(ctx.tensor(&format!("cosformer.vaug.{h}"), &[seq, pad])?);
            kv.push(ctx.tensor(&format!("cosformer.kv.{h}"), &[f, pad])?);
        }
        Ok(Self {
            seq,
            heads,
            hd: head_dim,
            pad,
            trig: trig_table(ctx, seq)?,
            qf: ctx.tensor("cosformer.qf", &[seq, heads * f])?,
            kt: ctx.tensor("cosformer.kt", &[heads * f, seq])?,
            vaug,
            kv,
            num: ctx.tensor("cosformer.num", &[heads, seq, pad])?,
        })
    }

    /// `o = cosformer(q, k, v)`: all `[seq, heads*hd]`, q and k after their ReLU.
    pub fn record(&self, plan: &mut PlanBuilder, q: &GpuTensor, k: &GpuTensor, v: &GpuTensor, o: &GpuTensor) -> Result<()> {
        let (seq, heads, hd, pad) = (self.seq, self.heads, self.hd, self.pad);
        let width = heads * hd;
        for (name, t) in [("q", q), ("k", k), ("v", v), ("o", o)] {
            if product(&[seq, width]) != Some(t.numel()) {
                return Err(Error::shape("cosformer", format!("{name} {:?}, expected [{seq}, {width}]", t.shape)));
            }
        }
        let ctx = plan.ctx();
        let feats = ctx.kernel(&kernels::COSFORMER_FEATS, &[])?;
        let f = 2 * hd;
        let u = |what, v| u32_of("cosformer", what, v);
        let base = CosformerFeatsParams {
            seq: u("seq", seq)?,
            heads: u("heads", heads)?,
            head_dim: u("head_dim", hd)?,
            pad: u("pad", pad)?,
            ..Default::default()
        };
        let fp =
            |mode: u32, head: usize| -> Result<CosformerFeatsParams> { Ok(CosformerFeatsParams { mode, head: u("head", head)?, ..base }) };
        let n = |count: usize| groups_for("cosformer", ctx, count);
        plan.dispatch(&feats, &fp(0, 0)?, &[&q.buffer, &self.trig.buffer, &self.qf.buffer], n(seq * heads * f)?);
        plan.dispatch(&feats, &fp(1, 0)?, &[&k.buffer, &self.trig.buffer, &self.kt.buffer], n(heads * f * seq)?);
        for h in 0..heads {
            plan.dispatch(&feats, &fp(2, h)?, &[&v.buffer, &self.trig.buffer, &self.vaug[h].buffer], n(seq * pad)?);
        }
        for h in 0..heads {
            // kv_h [2hd, pad] = kt_h [2hd, seq] x vaug_h [seq, pad]
            let kt_h = MatView { t: &self.kt, offset: h * f * seq, ld: seq };
            matmul(plan, kt_h, f, &Linear::rows(self.vaug[h].clone(), None)?, self.kv[h].mat(), Activation::None, false)?;
            // num_h [seq, pad] = qf_h [seq, 2hd] x kv_h [2hd, pad]
            let qf_h = MatView { t: &self.qf, offset: h * f, ld: heads * f };
            let num_h = MatView { t: &self.num, offset: h * seq * pad, ld: pad };
            matmul(plan, qf_h, seq, &Linear::rows(self.kv[h].clone(), None)?, num_h, Activation::None, false)?;
        }
        let norm = ctx.kernel(&kernels::COSFORMER_NORM, &[])?;
        let np = CosformerNormParams { seq: base.seq, heads: base.heads, head_dim: base.head_dim, pad: base.pad };
        plan.dispatch(&norm, &np, &[&self.num.buffer, &o.buffer], n(seq * width)?);
        Ok(())
    }
}
