//! CLIP ViT-L/14 vision encoder (docs/model.md §2), both cameras batched in one pass.
//!
//! Output: the last block's tokens before `ln_post`; camera b's token t (0-based, class token
//! excluded) is row `b*(T+1) + 1 + t` of [`Vit::tokens`].

use super::config::VisionConfig;
use super::Loader;
use crate::error::Result;
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::layernorm::LayerNormW;
use crate::ops::{self, AttentionShape, Linear};
use crate::weights::{Init, TensorSpec};

pub const PREFIX: &str = "vision_encoder.visual.";

struct Block {
    ln_1: LayerNormW,
    in_proj: Linear,
    out_proj: Linear,
    ln_2: LayerNormW,
    c_fc: Linear,
    c_proj: Linear,
}

struct Specs {
    conv1: TensorSpec,
    class_embedding: TensorSpec,
    positional_embedding: TensorSpec,
    ln_pre: [TensorSpec; 2],
    blocks: Vec<[TensorSpec; 12]>,
}

fn specs(c: &VisionConfig) -> Specs {
    let d = c.width;
    let p = c.patch_size;
    let n = |s: &str| format!("{PREFIX}{s}");
    let blocks = (0..c.layers)
        .map(|i| {
            let b = |s: &str| format!("{PREFIX}transformer.resblocks.{i}.{s}");
            [
                TensorSpec::new(b("ln_1.weight"), &[d], Init::One),
                TensorSpec::new(b("ln_1.bias"), &[d], Init::Small),
                TensorSpec::new(b("attn.in_proj_weight"), &[3 * d, d], Init::FanIn(d)),
                TensorSpec::new(b("attn.in_proj_bias"), &[3 * d], Init::Small),
                TensorSpec::new(b("attn.out_proj.weight"), &[d, d], Init::FanIn(d)),
                TensorSpec::new(b("attn.out_proj.bias"), &[d], Init::Small),
                TensorSpec::new(b("ln_2.weight"), &[d], Init::One),
                TensorSpec::new(b("ln_2.bias"), &[d], Init::Small),
                TensorSpec::new(b("mlp.c_fc.weight"), &[c.mlp_dim, d], Init::FanIn(d)),
                TensorSpec::new(b("mlp.c_fc.bias"), &[c.mlp_dim], Init::Small),
                TensorSpec::new(b("mlp.c_proj.weight"), &[d, c.mlp_dim], Init::FanIn(c.mlp_dim)),
                TensorSpec::new(b("mlp.c_proj.bias"), &[d], Init::Small),
            ]
        })
        .collect();
    Specs {
        conv1: TensorSpec::new(n("conv1.weight"), &[d, 3, p, p], Init::FanIn(3 * p * p)),
        class_embedding: TensorSpec::new(n("class_embedding"), &[d], Init::Std(0.5)),
        positional_embedding: TensorSpec::new(n("positional_embedding"), &[c.tokens() + 1, d], Init::Std(0.5)),
        ln_pre: [TensorSpec::new(n("ln_pre.weight"), &[d], Init::One), TensorSpec::new(n("ln_pre.bias"), &[d], Init::Small)],
        blocks,
    }
}

/// Every tensor the vision encoder reads.
pub fn tensor_specs(c: &VisionConfig) -> Vec<TensorSpec> {
    let s = specs(c);
    let mut v = vec![s.conv1, s.class_embedding, s.positional_embedding];
    v.extend(s.ln_pre);
    for b in s.blocks {
        v.extend(b);
    }
    v
}

/// The vision encoder with its weights and activation buffers for a fixed batch.
pub struct Vit {
    pub cfg: VisionConfig,
    pub batch: usize,
    conv1: Linear,
    class_embedding: GpuTensor,
    positional_embedding: GpuTensor,
    ln_pre: LayerNormW,
    blocks: Vec<Block>,
    /// Normalized images [B, 3, S, S]: written by the caller each step.
    pub images: GpuTensor,
    cols: GpuTensor,
    /// Patch embeddings [B*T, D] (conv1 output).
    pub patches: GpuTensor,
    /// The residual stream [B*(T+1), D]: after the last block, the output tokens.
    pub x: GpuTensor,
    h: GpuTensor,
    qkv: GpuTensor,
    attn: GpuTensor,
    mlp: GpuTensor,
}

impl Vit {
    pub fn load(ctx: &GpuContext, loader: &Loader, cfg: &VisionConfig, batch: usize) -> Result<Self> {
        cfg.validate()?;
        let s = specs(cfg);
        let eps = cfg.ln_eps;
        let mut blocks = Vec::with_capacity(cfg.layers);
        for b in &s.blocks {
            blocks.push(Block {
                ln_1: loader.layernorm(&b[0], Some(&b[1]), eps)?,
                in_proj: loader.linear(&b[2], Some(&b[3]))?,
                out_proj: loader.linear(&b[4], Some(&b[5]))?,
                ln_2: loader.layernorm(&b[6], Some(&b[7]), eps)?,
                c_fc: loader.linear(&b[8], Some(&b[9]))?,
                c_proj: loader.linear(&b[10], Some(&b[11]))?,
            });
        }
        let (d, t, sz) = (cfg.width, cfg.tokens(), cfg.image_size);
        let rows = batch * (t + 1);
        Ok(Self {
            cfg: cfg.clone(),
            batch,
            conv1: loader.linear(&s.conv1, None)?,
            class_embedding: loader.tensor(&s.class_embedding)?,
            positional_embedding: loader.tensor(&s.positional_embedding)?,
            ln_pre: loader.layernorm(&s.ln_pre[0], Some(&s.ln_pre[1]), eps)?,
            blocks,
            images: ctx.tensor("vit.images", &[batch, 3, sz, sz])?,
            cols: ctx.tensor("vit.cols", &[batch * t, 3 * cfg.patch_size * cfg.patch_size])?,
            patches: ctx.tensor("vit.patches", &[batch * t, d])?,
            x: ctx.tensor("vit.x", &[rows, d])?,
            h: ctx.tensor("vit.h", &[rows, d])?,
            qkv: ctx.tensor("vit.qkv", &[rows, 3 * d])?,
            attn: ctx.tensor("vit.attn", &[rows, d])?,
            mlp: ctx.tensor("vit.mlp", &[rows, cfg.mlp_dim])?,
        })
    }

    pub fn rows(&self) -> usize {
        self.batch * (self.cfg.tokens() + 1)
    }

    /// Patch embedding, class token, positions and `ln_pre` (result in `x`).
    pub fn record_embed(&self, plan: &mut PlanBuilder) -> Result<()> {
        let c = &self.cfg;
        let t = c.tokens();
        ops::patchify(plan, &self.images, self.batch, c.image_size, c.patch_size, &self.cols)?;
        ops::matmul(plan, self.cols.mat(), self.batch * t, &self.conv1, self.patches.mat(), ops::Activation::None, false)?;
        ops::vit_embed(plan, &self.patches, &self.class_embedding, &self.positional_embedding, self.batch, &self.h)?;
        ops::layernorm(plan, self.h.mat(), self.rows(), &self.ln_pre, self.x.mat())
    }

    /// One pre-LN residual block: `x += attn(ln_1 x)`, `x += mlp(ln_2 x)`.
    pub fn record_block(&self, plan: &mut PlanBuilder, i: usize) -> Result<()> {
        let c = &self.cfg;
        let b = &self.blocks[i];
        let rows = self.rows();
        let act = c.activation()?;
        ops::layernorm(plan, self.x.mat(), rows, &b.ln_1, self.h.mat())?;
        ops::matmul(plan, self.h.mat(), rows, &b.in_proj, self.qkv.mat(), ops::Activation::None, false)?;
        let shape = AttentionShape::fused_qkv(self.batch, c.tokens() + 1, c.heads, c.head_dim());
        ops::attention(plan, &shape, &self.qkv, &self.qkv, None, &self.attn)?;
        ops::matmul(plan, self.attn.mat(), rows, &b.out_proj, self.x.mat(), ops::Activation::None, true)?;
        ops::layernorm(plan, self.x.mat(), rows, &b.ln_2, self.h.mat())?;
        ops::matmul(plan, self.h.mat(), rows, &b.c_fc, self.mlp.mat(), act, false)?;
        ops::matmul(plan, self.mlp.mat(), rows, &b.c_proj, self.x.mat(), ops::Activation::None, true)
    }

    /// The whole encoder.
    pub fn record(&self, plan: &mut PlanBuilder) -> Result<()> {
        self.record_embed(plan)?;
        for i in 0..self.blocks.len() {
            self.record_block(plan, i)?;
        }
        Ok(())
    }

    /// The residual stream; see the module doc for where each camera's tokens are.
    pub fn tokens(&self) -> &GpuTensor {
        &self.x
    }
}
