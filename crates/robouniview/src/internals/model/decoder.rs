//! Feature-fusion decoder (docs/model.md §6): MPT-1B blocks, each preceded by an OpenFlamingo gated
//! cross-attention to the 464 media tokens. The policy reads `hidden_states[-1]`, the input of
//! the last block (default), or the llm-foundry variant: every layer then `norm_f`.
//!
//! The token embedding `wte` stays on the host: a prompt needs at most 32 of its rows, and the
//! paper's 50280 x 2048 matrix (412 MB) exceeds the 128 MiB storage-binding limit of many adapters.

use super::config::{check_heads, Bounds, FF_MULT, HEADS, LAYERS, LN_EPS, WIDTH};
use super::loader::{Gpu, Kind, LinearParts, Scope};
use super::perceiver::HEAD_DIM;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::layernorm::LayerNormW;
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, AttentionShape};
use crate::weights::Init;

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
    /// True for a tensor of a decoder layer this configuration does not run (the last one with
    /// `before_last`): a checkpoint holds it, the load never reads it.
    pub fn skips(&self, name: &str) -> bool {
        ["lang_encoder.gated_cross_attn_layers.", "lang_encoder.transformer.blocks."].iter().any(|p| {
            let layer = name.strip_prefix(p).and_then(|rest| rest.split('.').next()).and_then(|i| i.parse::<usize>().ok());
            layer.is_some_and(|i| i >= self.used_layers())
        })
    }

    pub fn validate(&self) -> Result<()> {
        WIDTH.check("decoder.d_model", self.d_model)?;
        HEADS.check("decoder.heads", self.heads)?;
        check_heads("decoder", self.d_model, "d_model", self.heads)?;
        LAYERS.check("decoder.layers", self.layers)?;
        if self.used_layers() == 0 {
            return Err(Error::Config(
                "`decoder.layers` = 1 with `hidden_layers` = \"before_last\" runs no layer (needs 2 or more)".into(),
            ));
        }
        FF_MULT.check("decoder.mlp_ratio", self.mlp_ratio)?;
        VOCAB.check("decoder.vocab", self.vocab)?;
        ALIBI_BIAS_MAX.check("decoder.alibi_bias_max", self.alibi_bias_max as f64)?;
        CROSS_HEADS.check("decoder.cross_heads", self.cross_heads)?;
        HEAD_DIM.check("decoder.cross_dim_head", self.cross_dim_head)?;
        if !self.cross_dim_head.is_multiple_of(4) {
            return Err(Error::Config(format!("`decoder.cross_dim_head` = {} must be a multiple of 4", self.cross_dim_head)));
        }
        FF_MULT.check("decoder.cross_ff_mult", self.cross_ff_mult)?;
        LN_EPS.check("decoder.ln_eps", self.ln_eps)
    }
}

/// Rows of the token embedding (paper 50280).
pub const VOCAB: Bounds<usize> = Bounds::new(1, 1 << 20);
/// ALiBi's `alibi_bias_max` (paper 8).
pub const ALIBI_BIAS_MAX: Bounds<f64> = Bounds::new(0.0, 64.0);
/// Gated cross-attention heads (paper 8).
pub const CROSS_HEADS: Bounds<usize> = Bounds::new(1, 64);

/// OpenFlamingo's gated cross-attention layer (`lang_encoder.gated_cross_attn_layers.N`).
struct CrossAttn<K: Kind> {
    norm: K::Norm,
    to_q: K::Linear,
    to_kv: K::Linear,
    /// tanh(attn_gate) folded into the weights at load.
    to_out: K::Linear,
    ff_norm: K::Norm,
    ff_up: K::Linear,
    /// tanh(ff_gate) folded in.
    ff_down: K::Linear,
}

/// An MPT block (`lang_encoder.transformer.blocks.N`): no biases, weight-only LayerNorms.
struct Block<K: Kind> {
    ln_1: K::Norm,
    wqkv: K::Linear,
    q_ln: K::Norm,
    k_ln: K::Norm,
    out_proj: K::Linear,
    ln_2: K::Norm,
    mlp_up: K::Linear,
    mlp_down: K::Linear,
}

pub(crate) struct Weights<K: Kind> {
    /// The token embedding `[vocab, d]`, kept on the host.
    wte: K::Host,
    cross: Vec<CrossAttn<K>>,
    blocks: Vec<Block<K>>,
    norm_f: Option<K::Norm>,
}

/// The decoder's tensors (`lang_encoder.*`) for media of `media_width`: the layers that run
/// ([`DecoderConfig::used_layers`]; the unused last one is not read) and, for `final_norm`,
/// `ln_f` (`norm_f` in llm-foundry).
pub(crate) fn weights<K: Kind>(vb: &Scope<K>, c: &DecoderConfig, media_width: usize) -> Result<Weights<K>> {
    c.validate()?;
    let (d, eps) = (c.d_model, c.ln_eps);
    let inner = c.cross_heads * c.cross_dim_head;
    let ff = d * c.cross_ff_mult;
    let lang = vb.pp("lang_encoder");
    let mut cross = Vec::new();
    let mut blocks = Vec::new();
    for i in 0..c.used_layers() {
        let x = lang.pp("gated_cross_attn_layers").pp(i);
        // The gates are constants at inference: tanh(gate) is folded into the output weights.
        let gated = |leaf: &str, n: usize, k: usize, gate: &str| {
            x.linear_parts(LinearParts::new(x.weight_spec(&format!("{leaf}.weight"), &[n, k])).tanh_gate(x.spec(
                gate,
                &[1],
                Init::Std(0.5),
            )))
        };
        cross.push(CrossAttn {
            to_out: gated("attn.to_out", d, inner, "attn_gate")?,
            ff_down: gated("ff.3", d, ff, "ff_gate")?,
            norm: x.layernorm("attn.norm", d, eps)?,
            to_q: x.linear_no_bias("attn.to_q", inner, d)?,
            to_kv: x.linear_no_bias("attn.to_kv", 2 * inner, media_width)?,
            ff_norm: x.layernorm("ff.0", d, eps)?,
            ff_up: x.linear_no_bias("ff.1", ff, d)?,
        });
        let b = lang.pp("transformer.blocks").pp(i);
        blocks.push(Block {
            ln_1: b.layernorm_no_bias("ln_1", d, eps)?,
            wqkv: b.linear_no_bias("attn.Wqkv", 3 * d, d)?,
            q_ln: b.layernorm_no_bias("attn.q_ln", d, eps)?,
            k_ln: b.layernorm_no_bias("attn.k_ln", d, eps)?,
            out_proj: b.linear_no_bias("attn.out_proj", d, d)?,
            ln_2: b.layernorm_no_bias("ln_2", d, eps)?,
            mlp_up: b.linear_no_bias("mlp.mlp_up", c.mlp_ratio * d, d)?,
            mlp_down: b.linear_no_bias("mlp.mlp_down", d, c.mlp_ratio * d)?,
        });
    }
    let norm_f = match c.hidden_layers {
        // `ln_f` in the `mosaic_gpt.py` shipped with MPT-1B.
        HiddenLayers::FinalNorm => Some(lang.layernorm_no_bias("transformer.ln_f", d, eps)?),
        HiddenLayers::BeforeLast => None,
    };
    Ok(Weights { cross, blocks, norm_f, wte: lang.host("transformer.wte.weight", &[c.vocab, d], Init::Std(0.02))? })
}

pub(crate) struct Decoder {
    cfg: DecoderConfig,
    media_rows: usize,
    w: Weights<Gpu>,
    /// Per MPT block, its q and k LayerNorms as one grouped LayerNorm (`ops::layernorm_groups`):
    /// the two gammas side by side, `[2 d]`, so both run in one dispatch over the qkv rows.
    qk_ln: Vec<LayerNormW>,
    /// This step's prompt embeddings (host gather from `wte`).
    embed: Vec<f32>,
    /// The prompt length last written (the first robot's, after a batch).
    tokens: usize,
    /// Prompts one plan runs together (at least 1): the activations have `batch * 32` rows.
    batch: usize,
    /// Residual stream `[batch * 32, d]`; rows b*T..(b+1)*T hold robot b's prompt, right-padded
    /// to the batch's longest, T. After the plan: the hidden state.
    x: GpuTensor,
    h: GpuTensor,
    q: GpuTensor,
    kv: GpuTensor,
    attn: GpuTensor,
    ff: GpuTensor,
    qkv: GpuTensor,
    /// The normalised q and k, side by side: `[batch * 32, 2 d]`.
    qk: GpuTensor,
    /// Output for the final-norm variant.
    out: GpuTensor,
}

pub const MAX_TOKENS: usize = crate::tokenizer::MAX_TOKENS;

impl Decoder {
    /// Activations for `batch` prompts at once (at least 1), each of up to 32 tokens.
    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, c: &DecoderConfig, media_rows: usize, batch: usize) -> Result<Self> {
        let d = c.d_model;
        let inner = c.cross_heads * c.cross_dim_head;
        let batch = batch.max(1);
        let t = MAX_TOKENS * batch;
        // The q and k gammas side by side, copied on the GPU once at load.
        let mut plan = PlanBuilder::new(ctx).without_timestamps();
        let mut qk_ln = Vec::with_capacity(w.blocks.len());
        for (i, b) in w.blocks.iter().enumerate() {
            let gamma = ctx.tensor(&format!("decoder.blocks.{i}.qk_ln"), &[2 * d])?;
            ops::copy(&mut plan, &b.q_ln.gamma, 0, &gamma, 0, d)?;
            ops::copy(&mut plan, &b.k_ln.gamma, 0, &gamma, d, d)?;
            qk_ln.push(LayerNormW { gamma, beta: None, eps: b.q_ln.eps });
        }
        plan.finish()?.run(ctx)?;
        Ok(Self {
            cfg: c.clone(),
            media_rows,
            w,
            qk_ln,
            embed: Vec::with_capacity(t * d),
            tokens: 0,
            batch,
            x: ctx.tensor("decoder.x", &[t, d])?,
            h: ctx.tensor("decoder.h", &[t, d])?,
            q: ctx.tensor("decoder.q", &[t, inner])?,
            kv: ctx.tensor("decoder.kv", &[batch * media_rows, 2 * inner])?,
            attn: ctx.tensor("decoder.attn", &[t, d.max(inner)])?,
            ff: ctx.tensor("decoder.ff", &[t, d * c.mlp_ratio.max(c.cross_ff_mult)])?,
            qkv: ctx.tensor("decoder.qkv", &[t, 3 * d])?,
            qk: ctx.tensor("decoder.qk", &[t, 2 * d])?,
            out: ctx.tensor("decoder.out", &[t, d])?,
        })
    }

    /// Write a prompt's token embeddings (a host gather from `wte`) into rows 0..T of the
    /// residual stream. Checks the length (1..=32) and every id before writing anything.
    pub(crate) fn write_prompt(&mut self, ctx: &GpuContext, ids: &[u32]) -> Result<()> {
        self.write_prompts(ctx, &[ids]).map(|_| ())
    }

    /// A prompt's length (1..=32) and ids (inside the vocabulary), checked without writing.
    pub(crate) fn check_prompt(&self, ids: &[u32]) -> Result<()> {
        let t = ids.len();
        if t == 0 || t > MAX_TOKENS {
            return Err(Error::BadInput { what: "prompt".into(), message: format!("{t} tokens (1..={MAX_TOKENS})") });
        }
        match ids.iter().find(|&&id| id as usize >= self.cfg.vocab) {
            Some(id) => {
                Err(Error::BadInput { what: "token id".into(), message: format!("{id} is outside the vocabulary of {}", self.cfg.vocab) })
            }
            None => Ok(()),
        }
    }

    /// Write several robots' prompts (at most the batch chosen at load), each right-padded to
    /// the longest, T, with copies of its last token: robot b's rows are b*T..(b+1)*T. Causal
    /// attention keeps the padding out of the real rows (docs/model.md §6). Every prompt is
    /// checked before anything is written; returns T.
    pub(crate) fn write_prompts(&mut self, ctx: &GpuContext, prompts: &[&[u32]]) -> Result<usize> {
        if prompts.is_empty() || prompts.len() > self.batch {
            return Err(Error::shape("decoder", format!("{} prompts at once, the load chose 1..={}", prompts.len(), self.batch)));
        }
        for ids in prompts {
            self.check_prompt(ids)?;
        }
        let t = prompts.iter().map(|p| p.len()).max().unwrap_or(1);
        let d = self.cfg.d_model;
        self.embed.clear();
        for ids in prompts {
            let last = ids[ids.len() - 1];
            for &id in ids.iter().chain(std::iter::repeat_n(&last, t - ids.len())) {
                let r = id as usize;
                self.embed.extend_from_slice(&self.w.wte[r * d..(r + 1) * d]);
            }
        }
        ctx.write_at(&self.x, 0, &self.embed)?;
        self.tokens = prompts[0].len();
        Ok(t)
    }

    /// [`Probe::Hidden`](super::probe::Probe::Hidden): rows 0..T of the hidden state of the last prompt written.
    pub(crate) fn read_hidden(&self, ctx: &GpuContext) -> Result<Vec<f32>> {
        let mut v = ctx.read(self.hidden())?;
        v.truncate(self.tokens * self.cfg.d_model);
        Ok(v)
    }

    /// The tensor holding the policy's hidden state after [`Decoder::record`].
    pub(crate) fn hidden(&self) -> &GpuTensor {
        if self.w.norm_f.is_some() {
            &self.out
        } else {
            &self.x
        }
    }

    /// Every layer for a prompt of `t` tokens, attending to `media` (`media_rows` x media width).
    pub(crate) fn record(&self, plan: &mut PlanBuilder, t: usize, media: &GpuTensor) -> Result<()> {
        self.record_batch(plan, 1, t, media)
    }

    /// Every layer for `batch` prompts of `t` tokens (padded) as `batch * t` rows, prompt b
    /// attending to its own media, rows b*media_rows.. of `media`. The matmuls and LayerNorms
    /// run over all rows at once (each weight read once per batch); attention per prompt.
    pub(crate) fn record_batch(&self, plan: &mut PlanBuilder, batch: usize, t: usize, media: &GpuTensor) -> Result<()> {
        if t == 0 || t > MAX_TOKENS {
            return Err(Error::BadInput { what: "prompt".into(), message: format!("{t} tokens (1..={MAX_TOKENS})") });
        }
        if batch == 0 || batch > self.batch || media.rows() < batch * self.media_rows {
            return Err(Error::shape(
                "decoder",
                format!("{batch} prompts over media {:?} (the load chose 1..={} of {} rows)", media.shape, self.batch, self.media_rows),
            ));
        }
        let (bt, seq_t) = (batch * t, t);
        let t = bt;
        let c = &self.cfg;
        let d = c.d_model;
        let inner = c.cross_heads * c.cross_dim_head;
        for ((xa, b), qk_ln) in self.w.cross.iter().zip(&self.w.blocks).zip(&self.qk_ln) {
            // Gated cross-attention: x += tanh(g) * to_out(attn(to_q(LN x), to_kv(media))).
            ops::layernorm(plan, self.x.mat(), t, &xa.norm, self.h.mat())?;
            ops::matmul(plan, self.h.mat(), t, &xa.to_q, self.q.mat(), Activation::None, false)?;
            ops::matmul(plan, media.mat(), batch * self.media_rows, &xa.to_kv, self.kv.mat(), Activation::None, false)?;
            let cross = AttentionShape {
                batch,
                heads: c.cross_heads,
                head_dim: c.cross_dim_head,
                seq_q: seq_t,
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
            // q_ln(q) and k_ln(k): the first 2 d values of each qkv row, one dispatch.
            ops::layernorm_groups(plan, MatView { t: &self.qkv, offset: 0, ld: 3 * d }, t, 2, qk_ln, self.qk.mat())?;
            let hd = c.head_dim();
            let selfattn = AttentionShape {
                batch,
                heads: c.heads,
                head_dim: hd,
                seq_q: seq_t,
                seq_k: seq_t,
                q_offset: 0,
                q_stride: 2 * d,
                k_offset: d,
                v_offset: 2 * d,
                k_stride: 2 * d,
                v_stride: 3 * d,
                o_stride: d,
                scale: 1.0 / (hd as f32).sqrt(),
                causal: true,
                alibi_max: c.alibi_bias_max,
            };
            let attn_d = MatView { t: &self.attn, offset: 0, ld: d };
            ops::attention_kv(plan, &selfattn, &self.qk, &self.qk, &self.qkv, None, &self.attn)?;
            ops::matmul(plan, attn_d, t, &b.out_proj, self.x.mat(), Activation::None, true)?;
            ops::layernorm(plan, self.x.mat(), t, &b.ln_2, self.h.mat())?;
            let mlp_view = MatView { t: &self.ff, offset: 0, ld: d * c.mlp_ratio };
            ops::matmul(plan, self.h.mat(), t, &b.mlp_up, mlp_view, Activation::Gelu, false)?;
            ops::matmul(plan, mlp_view, t, &b.mlp_down, self.x.mat(), Activation::None, true)?;
        }
        if let Some(n) = &self.w.norm_f {
            ops::layernorm(plan, self.x.mat(), t, n, self.out.mat())?;
        }
        Ok(())
    }
}
