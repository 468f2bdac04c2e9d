//! OpenFlamingo's PerceiverResampler (docs/model.md §5): 64 learned latents cross-attend to the gripper
//! camera's tokens (keys/values over concat(media, latents)), with a feed-forward after each
//! attention, and a final LayerNorm. Output rows go straight into the media buffer.

use super::Loader;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::layernorm::LayerNormW;
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, AttentionShape, Linear};
use crate::weights::{Init, TensorSpec};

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
        if self.layers == 0
            || self.heads == 0
            || self.latents == 0
            || self.ff_mult == 0
            || !self.dim_head.is_multiple_of(4)
            || self.dim_head > 128
            || self.dim_head == 0
        {
            return Err(Error::Config(format!("perceiver: {self:?} (dim_head must be a multiple of 4, at most 128)")));
        }
        Ok(())
    }
}

pub const PREFIX: &str = "perceiver.";

struct Layer {
    norm_media: LayerNormW,
    norm_latents: LayerNormW,
    to_q: Linear,
    to_kv: Linear,
    to_out: Linear,
    ff_norm: LayerNormW,
    ff_up: Linear,
    ff_down: Linear,
}

fn ln(name: String, d: usize) -> [TensorSpec; 2] {
    TensorSpec::layernorm(&name, d)
}

fn w(name: String, n: usize, k: usize) -> TensorSpec {
    TensorSpec::weight(&name, n, k)
}

struct Specs {
    latents: TensorSpec,
    #[allow(clippy::type_complexity)]
    layers: Vec<([TensorSpec; 2], [TensorSpec; 2], TensorSpec, TensorSpec, TensorSpec, [TensorSpec; 2], TensorSpec, TensorSpec)>,
    norm: [TensorSpec; 2],
}

fn specs(c: &PerceiverConfig, d: usize) -> Specs {
    let inner = c.heads * c.dim_head;
    let ff = d * c.ff_mult;
    let layers = (0..c.layers)
        .map(|i| {
            let a = |s: &str| format!("{PREFIX}layers.{i}.0.{s}");
            let f = |s: &str| format!("{PREFIX}layers.{i}.1.{s}");
            (
                ln(a("norm_media"), d),
                ln(a("norm_latents"), d),
                w(a("to_q"), inner, d),
                w(a("to_kv"), 2 * inner, d),
                w(a("to_out"), d, inner),
                ln(f("0"), d),
                w(f("1"), ff, d),
                w(f("3"), d, ff),
            )
        })
        .collect();
    Specs {
        latents: TensorSpec::new(format!("{PREFIX}latents"), &[c.latents, d], Init::Std(1.0)),
        layers,
        norm: ln(format!("{PREFIX}norm"), d),
    }
}

pub fn tensor_specs(c: &PerceiverConfig, d: usize) -> Vec<TensorSpec> {
    let s = specs(c, d);
    let mut v = vec![s.latents];
    for (a, b, q, kv, o, f0, f1, f3) in s.layers {
        v.extend(a);
        v.extend(b);
        v.extend([q, kv, o]);
        v.extend(f0);
        v.extend([f1, f3]);
    }
    v.extend(s.norm);
    v
}

pub struct Perceiver {
    pub cfg: PerceiverConfig,
    width: usize,
    media_rows: usize,
    latents_init: GpuTensor,
    layers: Vec<Layer>,
    norm: LayerNormW,
    /// The latents being refined `[latents, D]`.
    pub latents: GpuTensor,
    /// concat(norm_media(x), norm_latents(latents)) `[media + latents, D]`.
    kv_in: GpuTensor,
    q: GpuTensor,
    kv: GpuTensor,
    attn: GpuTensor,
    h: GpuTensor,
    ff: GpuTensor,
}

impl Perceiver {
    pub fn load(ctx: &GpuContext, loader: &Loader, c: &PerceiverConfig, width: usize, media_rows: usize) -> Result<Self> {
        c.validate()?;
        let s = specs(c, width);
        let mut layers = Vec::new();
        for (a, b, q, kv, o, f0, f1, f3) in &s.layers {
            layers.push(Layer {
                norm_media: loader.layernorm(&a[0], Some(&a[1]), 1e-5)?,
                norm_latents: loader.layernorm(&b[0], Some(&b[1]), 1e-5)?,
                to_q: loader.linear(q, None)?,
                to_kv: loader.linear(kv, None)?,
                to_out: loader.linear(o, None)?,
                ff_norm: loader.layernorm(&f0[0], Some(&f0[1]), 1e-5)?,
                ff_up: loader.linear(f1, None)?,
                ff_down: loader.linear(f3, None)?,
            });
        }
        let inner = c.heads * c.dim_head;
        let n = c.latents;
        Ok(Self {
            cfg: c.clone(),
            width,
            media_rows,
            latents_init: loader.tensor(&s.latents)?,
            layers,
            norm: loader.layernorm(&s.norm[0], Some(&s.norm[1]), 1e-5)?,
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
    pub fn record(&self, plan: &mut PlanBuilder, media: &GpuTensor, dst: MatView) -> Result<()> {
        let c = &self.cfg;
        let (n, m, d) = (c.latents, self.media_rows, self.width);
        let inner = c.heads * c.dim_head;
        // Latents start from the learned values every step.
        ops::copy(plan, &self.latents_init, 0, &self.latents, 0, n * d)?;
        for l in &self.layers {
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
        ops::layernorm(plan, self.latents.mat(), n, &self.norm, dst)
    }
}
