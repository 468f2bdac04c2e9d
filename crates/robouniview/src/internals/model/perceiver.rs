//! OpenFlamingo's PerceiverResampler (docs/model.md §5): 64 learned latents cross-attend to the gripper
//! camera's tokens (keys/values over concat(media, latents)), with a feed-forward after each
//! attention, and a final LayerNorm. Output rows go straight into the media buffer.

use super::config::{Bounds, FF_MULT, LAYERS};
use super::loader::{Gpu, Kind, Scope};
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, AttentionShape};
use crate::weights::Init;

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PerceiverConfig {
    pub layers: usize,
    pub heads: usize,
    pub dim_head: usize,
    pub latents: usize,
    pub ff_mult: usize,
}

impl Default for PerceiverConfig {
    fn default() -> Self {
        Self { layers: 6, heads: 8, dim_head: 64, latents: 64, ff_mult: 4 }
    }
}

impl PerceiverConfig {
    pub fn validate(&self) -> Result<()> {
        LAYERS.check("perceiver.layers", self.layers)?;
        PERCEIVER_HEADS.check("perceiver.heads", self.heads)?;
        HEAD_DIM.check("perceiver.dim_head", self.dim_head)?;
        if !self.dim_head.is_multiple_of(4) {
            return Err(Error::Config(format!("`perceiver.dim_head` = {} must be a multiple of 4", self.dim_head)));
        }
        LATENTS.check("perceiver.latents", self.latents)?;
        FF_MULT.check("perceiver.ff_mult", self.ff_mult)
    }
}

/// Perceiver heads (paper 8).
pub const PERCEIVER_HEADS: Bounds<usize> = Bounds::new(1, 64);
/// Width of one attention head given as `dim_head` (perceiver, cross-attention; paper 64): a
/// multiple of 4.
pub const HEAD_DIM: Bounds<usize> = Bounds::new(4, 128);
/// Perceiver latents, the gripper branch's tokens (paper 64).
pub const LATENTS: Bounds<usize> = Bounds::new(1, 1024);

/// One layer: `layers.i.0` is the attention, `layers.i.1` the feed-forward
/// (`Sequential(LayerNorm, Linear, GELU, Linear)`, hence `.0`, `.1`, `.3`).
struct Layer<K: Kind> {
    norm_media: K::Norm,
    norm_latents: K::Norm,
    to_q: K::Linear,
    to_kv: K::Linear,
    to_out: K::Linear,
    ff_norm: K::Norm,
    ff_up: K::Linear,
    ff_down: K::Linear,
}

pub(crate) struct Weights<K: Kind> {
    latents: K::Tensor,
    layers: Vec<Layer<K>>,
    norm: K::Norm,
}

/// The perceiver's tensors (`perceiver.*`) for media of width `d`.
pub(crate) fn weights<K: Kind>(vb: &Scope<K>, c: &PerceiverConfig, d: usize) -> Result<Weights<K>> {
    c.validate()?;
    let inner = c.heads * c.dim_head;
    let ff = d * c.ff_mult;
    let vb = vb.pp("perceiver");
    let layer = |i: usize| -> Result<Layer<K>> {
        let a = vb.pp("layers").pp(i).pp(0);
        let f = vb.pp("layers").pp(i).pp(1);
        Ok(Layer {
            norm_media: a.layernorm("norm_media", d, 1e-5)?,
            norm_latents: a.layernorm("norm_latents", d, 1e-5)?,
            to_q: a.linear_no_bias("to_q", inner, d)?,
            to_kv: a.linear_no_bias("to_kv", 2 * inner, d)?,
            to_out: a.linear_no_bias("to_out", d, inner)?,
            ff_norm: f.layernorm("0", d, 1e-5)?,
            ff_up: f.linear_no_bias("1", ff, d)?,
            ff_down: f.linear_no_bias("3", d, ff)?,
        })
    };
    Ok(Weights {
        layers: (0..c.layers).map(layer).collect::<Result<_>>()?,
        latents: vb.tensor("latents", &[c.latents, d], Init::Std(1.0))?,
        norm: vb.layernorm("norm", d, 1e-5)?,
    })
}

pub(crate) struct Perceiver {
    cfg: PerceiverConfig,
    width: usize,
    media_rows: usize,
    w: Weights<Gpu>,
    /// The latents being refined `[latents, D]`.
    latents: GpuTensor,
    /// concat(norm_media(x), norm_latents(latents)) `[media + latents, D]`.
    kv_in: GpuTensor,
    q: GpuTensor,
    kv: GpuTensor,
    attn: GpuTensor,
    h: GpuTensor,
    ff: GpuTensor,
}

impl Perceiver {
    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, c: &PerceiverConfig, width: usize, media_rows: usize) -> Result<Self> {
        let inner = c.heads * c.dim_head;
        let n = c.latents;
        Ok(Self {
            cfg: c.clone(),
            width,
            media_rows,
            w,
            latents: ctx.tensor("perceiver.latents", &[n, width])?,
            kv_in: ctx.tensor("perceiver.kv_in", &[media_rows + n, width])?,
            q: ctx.tensor("perceiver.q", &[n, inner])?,
            kv: ctx.tensor("perceiver.kv", &[media_rows + n, 2 * inner])?,
            attn: ctx.tensor("perceiver.attn", &[n, inner])?,
            h: ctx.tensor("perceiver.h", &[n, width])?,
            ff: ctx.tensor("perceiver.ff", &[n, width * c.ff_mult])?,
        })
    }

    /// Resample `media` (`media_rows` tokens) into `dst` (`latents` rows).
    pub(crate) fn record(&self, plan: &mut PlanBuilder, media: &GpuTensor, dst: MatView) -> Result<()> {
        let c = &self.cfg;
        let (n, m, d) = (c.latents, self.media_rows, self.width);
        let inner = c.heads * c.dim_head;
        // Latents start from the learned values every step.
        ops::copy(plan, &self.w.latents, 0, &self.latents, 0, n * d)?;
        for l in &self.w.layers {
            let lat_in = MatView { t: &self.kv_in, offset: m * d, ld: d };
            ops::layernorm(plan, media.mat(), m, &l.norm_media, self.kv_in.mat())?;
            ops::layernorm(plan, self.latents.mat(), n, &l.norm_latents, lat_in)?;
            ops::matmul(plan, lat_in, n, &l.to_q, self.q.mat(), Activation::None, false)?;
            ops::matmul(plan, self.kv_in.mat(), m + n, &l.to_kv, self.kv.mat(), Activation::None, false)?;
            let shape = AttentionShape {
                batch: 1,
                heads: c.heads,
                head_dim: c.dim_head,
                seq_q: n,
                seq_k: m + n,
                q_offset: 0,
                q_stride: inner,
                k_offset: 0,
                v_offset: inner,
                k_stride: 2 * inner,
                v_stride: 2 * inner,
                o_stride: inner,
                scale: 1.0 / (c.dim_head as f32).sqrt(),
                causal: false,
                alibi_max: 0.0,
            };
            ops::attention(plan, &shape, &self.q, &self.kv, None, &self.attn)?;
            ops::matmul(plan, self.attn.mat(), n, &l.to_out, self.latents.mat(), Activation::None, true)?;
            ops::layernorm(plan, self.latents.mat(), n, &l.ff_norm, self.h.mat())?;
            ops::matmul(plan, self.h.mat(), n, &l.ff_up, self.ff.mat(), Activation::Gelu, false)?;
            ops::matmul(plan, self.ff.mat(), n, &l.ff_down, self.latents.mat(), Activation::None, true)?;
        }
        ops::layernorm(plan, self.latents.mat(), n, &self.w.norm, dst)
    }
}
