//! Feature-fusion decoder (docs/model.md §6): MPT-1B blocks, each preceded by an OpenFlamingo gated
//! cross-attention to the 464 media tokens. The policy reads `hidden_states[-1]`, the input of
//! the last block (default), or the llm-foundry variant: every layer then `norm_f`.
//!
//! The token embedding `wte` stays on the host: a prompt needs at most 32 of its rows, and the
//! paper's 50280 x 2048 matrix (412 MB) exceeds the 128 MiB storage-binding limit of many adapters.

use super::Loader;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::layernorm::LayerNormW;
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, AttentionShape, Linear};
use crate::weights::{Init, TensorSpec};

/// Which hidden state the policy reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HiddenLayers {
    /// `hidden_states[-1]` of the `mosaic_gpt.py` shipped with mpt-1b-redpajama-200b-dolly:
    /// the input of the last layer (layers - 1 layers run).
    BeforeLast,
    /// llm-foundry MPT: all layers, then `norm_f`.
    FinalNorm,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecoderConfig {
    pub d_model: usize,
    pub heads: usize,
    pub layers: usize,
    pub mlp_ratio: usize,
    pub vocab: usize,
    pub alibi_bias_max: f32,
    pub cross_heads: usize,
    pub cross_dim_head: usize,
    pub cross_ff_mult: usize,
    pub hidden_layers: HiddenLayers,
    pub ln_eps: f64,
}

impl Default for DecoderConfig {
    fn default() -> Self {
        Self {
            d_model: 2048,
            heads: 16,
            layers: 24,
            mlp_ratio: 4,
            vocab: 50280,
            alibi_bias_max: 8.0,
            cross_heads: 8,
            cross_dim_head: 64,
            cross_ff_mult: 4,
            hidden_layers: HiddenLayers::BeforeLast,
            ln_eps: 1e-5,
        }
    }
}

impl DecoderConfig {
    pub fn head_dim(&self) -> usize {
        self.d_model / self.heads.max(1)
    }
    pub fn used_layers(&self) -> usize {
        match self.hidden_layers {
            HiddenLayers::BeforeLast => self.layers.saturating_sub(1),
            HiddenLayers::FinalNorm => self.layers,
        }
    }
    pub fn validate(&self) -> Result<()> {
        let ok = self.heads > 0
            && self.d_model.is_multiple_of(self.heads)
            && self.head_dim().is_multiple_of(4)
            && self.head_dim() <= 128
            && self.cross_dim_head.is_multiple_of(4)
            && self.cross_dim_head <= 128
            && self.cross_heads > 0
            && self.layers >= 1
            && self.vocab > 0
            && self.used_layers() >= 1;
        if !ok {
            return Err(Error::Config(format!("decoder: {self:?} (head dims must be multiples of 4, at most 128)")));
        }
        Ok(())
    }
}

pub const WTE: &str = "lang_encoder.transformer.wte.weight";
/// The final LayerNorm, `ln_f` in the `mosaic_gpt.py` shipped with MPT-1B.
pub const NORM_F: &str = "lang_encoder.transformer.ln_f.weight";

struct CrossAttn {
    norm: LayerNormW,
    to_q: Linear,
    to_kv: Linear,
    /// tanh(attn_gate) folded into the weights at load.
    to_out: Linear,
    ff_norm: LayerNormW,
    ff_up: Linear,
    /// tanh(ff_gate) folded in.
    ff_down: Linear,
}

struct Block {
    ln_1: LayerNormW,
    wqkv: Linear,
    q_ln: LayerNormW,
    k_ln: LayerNormW,
    out_proj: Linear,
    ln_2: LayerNormW,
    mlp_up: Linear,
    mlp_down: Linear,
}

/// A bias-free weight `[n, k]`; `name` is the full tensor name.
fn w(name: String, n: usize, k: usize) -> TensorSpec {
    TensorSpec::new(name, &[n, k], Init::FanIn(k))
}

struct LayerSpecs {
    x: Vec<TensorSpec>, // norm.w, norm.b, to_q, to_kv, to_out, attn_gate, ff.0.w, ff.0.b, ff.1, ff.3, ff_gate
    b: Vec<TensorSpec>, // ln_1, Wqkv, q_ln, k_ln, out_proj, ln_2, mlp_up, mlp_down
}

fn layer_specs(c: &DecoderConfig, media_width: usize, i: usize) -> LayerSpecs {
    let d = c.d_model;
    let inner = c.cross_heads * c.cross_dim_head;
    let ff = d * c.cross_ff_mult;
    let x = |s: &str| format!("lang_encoder.gated_cross_attn_layers.{i}.{s}");
    let b = |s: &str| format!("lang_encoder.transformer.blocks.{i}.{s}");
    let gate = |n: String| TensorSpec::new(n, &[1], Init::Std(0.5));
    LayerSpecs {
        x: vec![
            TensorSpec::new(x("attn.norm.weight"), &[d], Init::One),
            TensorSpec::new(x("attn.norm.bias"), &[d], Init::Small),
            w(x("attn.to_q.weight"), inner, d),
            w(x("attn.to_kv.weight"), 2 * inner, media_width),
            w(x("attn.to_out.weight"), d, inner),
            gate(x("attn_gate")),
            TensorSpec::new(x("ff.0.weight"), &[d], Init::One),
            TensorSpec::new(x("ff.0.bias"), &[d], Init::Small),
            w(x("ff.1.weight"), ff, d),
            w(x("ff.3.weight"), d, ff),
            gate(x("ff_gate")),
        ],
        b: vec![
            TensorSpec::new(b("ln_1.weight"), &[d], Init::One),
            w(b("attn.Wqkv.weight"), 3 * d, d),
            TensorSpec::new(b("attn.q_ln.weight"), &[d], Init::One),
            TensorSpec::new(b("attn.k_ln.weight"), &[d], Init::One),
            w(b("attn.out_proj.weight"), d, d),
            TensorSpec::new(b("ln_2.weight"), &[d], Init::One),
            w(b("mlp.mlp_up.weight"), c.mlp_ratio * d, d),
            w(b("mlp.mlp_down.weight"), d, c.mlp_ratio * d),
        ],
    }
}

pub fn wte_spec(c: &DecoderConfig) -> TensorSpec {
    TensorSpec::new(WTE, &[c.vocab, c.d_model], Init::Std(0.02))
}

/// Every tensor the decoder reads (the unused last layer is not required).
pub fn tensor_specs(c: &DecoderConfig, media_width: usize) -> Vec<TensorSpec> {
    let mut v = vec![wte_spec(c)];
    for i in 0..c.used_layers() {
        let s = layer_specs(c, media_width, i);
        v.extend(s.x);
        v.extend(s.b);
    }
    if c.hidden_layers == HiddenLayers::FinalNorm {
        v.push(TensorSpec::new(NORM_F, &[c.d_model], Init::One));
    }
    v
}

pub struct Decoder {
    pub cfg: DecoderConfig,
    media_rows: usize,
    /// Host copy of the token embedding.
    wte: Vec<f32>,
    cross: Vec<CrossAttn>,
    blocks: Vec<Block>,
    norm_f: Option<LayerNormW>,
    /// Residual stream `[32, d]`; rows 0..T hold the prompt. After the plan: the hidden state.
    pub x: GpuTensor,
    h: GpuTensor,
    q: GpuTensor,
    kv: GpuTensor,
    attn: GpuTensor,
    ff: GpuTensor,
    qkv: GpuTensor,
    qn: GpuTensor,
    kn: GpuTensor,
    /// Output for the final-norm variant.
    pub out: GpuTensor,
}

pub const MAX_TOKENS: usize = crate::tokenizer::MAX_TOKENS;

impl Decoder {
    pub fn load(ctx: &GpuContext, loader: &Loader, c: &DecoderConfig, media_width: usize, media_rows: usize) -> Result<Self> {
        c.validate()?;
        let d = c.d_model;
        let eps = c.ln_eps;
        let mut cross = Vec::new();
        let mut blocks = Vec::new();
        for i in 0..c.used_layers() {
            let s = layer_specs(c, media_width, i);
            let gate = |spec: &TensorSpec| -> Result<f32> { Ok(loader.src.load(spec)?[0].tanh()) };
            // The gates are constants at inference: fold tanh(gate) into the output weights.
            let to_out = loader.linear_scaled(&s.x[4], None, gate(&s.x[5])?)?;
            let ff_down = loader.linear_scaled(&s.x[9], None, gate(&s.x[10])?)?;
            cross.push(CrossAttn {
                norm: loader.layernorm(&s.x[0], Some(&s.x[1]), eps)?,
                to_q: loader.linear(&s.x[2], None)?,
                to_kv: loader.linear(&s.x[3], None)?,
                to_out,
                ff_norm: loader.layernorm(&s.x[6], Some(&s.x[7]), eps)?,
                ff_up: loader.linear(&s.x[8], None)?,
                ff_down,
            });
            blocks.push(Block {
                ln_1: loader.layernorm(&s.b[0], None, eps)?,
                wqkv: loader.linear(&s.b[1], None)?,
                q_ln: loader.layernorm(&s.b[2], None, eps)?,
                k_ln: loader.layernorm(&s.b[3], None, eps)?,
                out_proj: loader.linear(&s.b[4], None)?,
                ln_2: loader.layernorm(&s.b[5], None, eps)?,
                mlp_up: loader.linear(&s.b[6], None)?,
                mlp_down: loader.linear(&s.b[7], None)?,
            });
        }
        let norm_f = match c.hidden_layers {
            HiddenLayers::FinalNorm => Some(loader.layernorm(&TensorSpec::new(NORM_F, &[d], Init::One), None, eps)?),
            HiddenLayers::BeforeLast => None,
        };
        let inner = c.cross_heads * c.cross_dim_head;
        let t = MAX_TOKENS;
        Ok(Self {
            cfg: c.clone(),
            media_rows,
            wte: loader.src.load(&wte_spec(c))?,
            cross,
            blocks,
            norm_f,
            x: ctx.tensor("decoder.x", &[t, d])?,
            h: ctx.tensor("decoder.h", &[t, d])?,
            q: ctx.tensor("decoder.q", &[t, inner])?,
            kv: ctx.tensor("decoder.kv", &[media_rows, 2 * inner])?,
            attn: ctx.tensor("decoder.attn", &[t, d.max(inner)])?,
            ff: ctx.tensor("decoder.ff", &[t, d * c.mlp_ratio.max(c.cross_ff_mult)])?,
            qkv: ctx.tensor("decoder.qkv", &[t, 3 * d])?,
            qn: ctx.tensor("decoder.qn", &[t, d])?,
            kn: ctx.tensor("decoder.kn", &[t, d])?,
            out: ctx.tensor("decoder.out", &[t, d])?,
        })
    }

    /// Token embeddings of a prompt (host gather), ready for [`GpuContext::write`] into rows 0..T of `x`.
    pub fn embed(&self, ids: &[u32], out: &mut Vec<f32>) -> Result<()> {
        let d = self.cfg.d_model;
        out.clear();
        for &id in ids {
            let r = id as usize;
            if r >= self.cfg.vocab {
                return Err(Error::BadInput {
                    what: "token id".into(),
                    message: format!("{id} is outside the vocabulary of {}", self.cfg.vocab),
                });
            }
            out.extend_from_slice(&self.wte[r * d..(r + 1) * d]);
        }
        Ok(())
    }

    /// The tensor holding the policy's hidden state after [`Decoder::record`].
    pub fn hidden(&self) -> &GpuTensor {
        if self.norm_f.is_some() {
            &self.out
        } else {
            &self.x
        }
    }

    /// Every layer for a prompt of `t` tokens, attending to `media` (`media_rows` x media width).
    pub fn record(&self, plan: &mut PlanBuilder, t: usize, media: &GpuTensor) -> Result<()> {
        if t == 0 || t > MAX_TOKENS {
            return Err(Error::BadInput { what: "prompt".into(), message: format!("{t} tokens (1..={MAX_TOKENS})") });
        }
        let c = &self.cfg;
        let d = c.d_model;
        let inner = c.cross_heads * c.cross_dim_head;
        for (xa, b) in self.cross.iter().zip(&self.blocks) {
            // Gated cross-attention: x += tanh(g) * to_out(attn(to_q(LN x), to_kv(media))).
            ops::layernorm(plan, self.x.mat(), t, &xa.norm, self.h.mat())?;
            ops::matmul(plan, self.h.mat(), t, &xa.to_q, self.q.mat(), Activation::None, false)?;
            ops::matmul(plan, media.mat(), self.media_rows, &xa.to_kv, self.kv.mat(), Activation::None, false)?;
            let cross = AttentionShape {
                batch: 1,
                heads: c.cross_heads,
                head_dim: c.cross_dim_head,
                seq_q: t,
                seq_k: self.media_rows,
                q_offset: 0,
                q_stride: inner,
                k_offset: 0,
                v_offset: inner,
                k_stride: 2 * inner,
                v_stride: 2 * inner,
                o_stride: inner,
                scale: 1.0 / (c.cross_dim_head as f32).sqrt(),
                causal: false,
                alibi_max: 0.0,
            };
            let attn_inner = MatView { t: &self.attn, offset: 0, ld: inner };
            ops::attention(plan, &cross, &self.q, &self.kv, None, &self.attn)?;
            ops::matmul(plan, attn_inner, t, &xa.to_out, self.x.mat(), Activation::None, true)?;
            ops::layernorm(plan, self.x.mat(), t, &xa.ff_norm, self.h.mat())?;
            let ff_view = MatView { t: &self.ff, offset: 0, ld: d * c.cross_ff_mult };
            ops::matmul(plan, self.h.mat(), t, &xa.ff_up, ff_view, Activation::Gelu, false)?;
            ops::matmul(plan, ff_view, t, &xa.ff_down, self.x.mat(), Activation::None, true)?;

            // MPT block: causal ALiBi attention with q/k LayerNorms, then the GELU MLP.
            ops::layernorm(plan, self.x.mat(), t, &b.ln_1, self.h.mat())?;
            ops::matmul(plan, self.h.mat(), t, &b.wqkv, self.qkv.mat(), Activation::None, false)?;
            ops::layernorm(plan, MatView { t: &self.qkv, offset: 0, ld: 3 * d }, t, &b.q_ln, self.qn.mat())?;
            ops::layernorm(plan, MatView { t: &self.qkv, offset: d, ld: 3 * d }, t, &b.k_ln, self.kn.mat())?;
            let hd = c.head_dim();
            let selfattn = AttentionShape {
                batch: 1,
                heads: c.heads,
                head_dim: hd,
                seq_q: t,
                seq_k: t,
                q_offset: 0,
                q_stride: d,
                k_offset: 0,
                v_offset: 2 * d,
                k_stride: d,
                v_stride: 3 * d,
                o_stride: d,
                scale: 1.0 / (hd as f32).sqrt(),
                causal: true,
                alibi_max: c.alibi_bias_max,
            };
            let attn_d = MatView { t: &self.attn, offset: 0, ld: d };
            ops::attention_kv(plan, &selfattn, &self.qn, &self.kn, &self.qkv, None, &self.attn)?;
            ops::matmul(plan, attn_d, t, &b.out_proj, self.x.mat(), Activation::None, true)?;
            ops::layernorm(plan, self.x.mat(), t, &b.ln_2, self.h.mat())?;
            let mlp_view = MatView { t: &self.ff, offset: 0, ld: d * c.mlp_ratio };
            ops::matmul(plan, self.h.mat(), t, &b.mlp_up, mlp_view, Activation::Gelu, false)?;
            ops::matmul(plan, mlp_view, t, &b.mlp_down, self.x.mat(), Activation::None, true)?;
        }
        if let Some(n) = &self.norm_f {
            ops::layernorm(plan, self.x.mat(), t, n, self.out.mat())?;
        }
        Ok(())
    }
}
