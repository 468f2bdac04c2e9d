//! CLIP ViT-L/14 vision encoder (docs/model.md §2), both cameras batched in one pass.
//!
//! Output: the last block's tokens before `ln_post`; camera b's token t (0-based, class token
//! excluded) is row `b*(T+1) + 1 + t` of the residual stream ([`Probe::VitStream`]).

use super::config::VisionConfig;
use super::loader::{Gpu, HasWeights, Kind, LinearParts, Loader, Scope};
use super::probe::{Part, Probe, Stepwise};
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::{self, AttentionShape};
use crate::ops::{Placement, WeightStorage};
use crate::weights::{Init, WeightSource};

struct Block<K: Kind> {
    ln_1: K::Norm,
    in_proj: K::Linear,
    out_proj: K::Linear,
    ln_2: K::Norm,
    c_fc: K::Linear,
    c_proj: K::Linear,
}

pub(crate) struct Weights<K: Kind> {
    conv1: K::Linear,
    class_embedding: K::Tensor,
    positional_embedding: K::Tensor,
    ln_pre: K::Norm,
    blocks: Vec<Block<K>>,
}

/// open_clip's `VisionTransformer` under `vision_encoder.visual`.
impl HasWeights for VisionConfig {
    type Weights<K: Kind> = Weights<K>;
    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Weights<K>> {
        let c = self;
        c.validate()?;
        let (d, p, eps) = (c.width, c.patch_size, c.ln_eps);
        let vb = vb.pp("vision_encoder.visual");
        let block = |i: usize| -> Result<Block<K>> {
            let b = vb.pp("transformer.resblocks").pp(i);
            // nn.MultiheadAttention keeps q, k, v in one `in_proj_weight` / `in_proj_bias`.
            let in_proj = LinearParts::new(b.weight_spec("attn.in_proj_weight", &[3 * d, d])).bias(b.bias_spec("attn.in_proj_bias", 3 * d));
            Ok(Block {
                ln_1: b.layernorm("ln_1", d, eps)?,
                in_proj: b.linear_parts(in_proj)?,
                out_proj: b.linear("attn.out_proj", d, d)?,
                ln_2: b.layernorm("ln_2", d, eps)?,
                c_fc: b.linear("mlp.c_fc", c.mlp_dim, d)?,
                c_proj: b.linear("mlp.c_proj", d, c.mlp_dim)?,
            })
        };
        Ok(Weights {
            blocks: (0..c.layers).map(block).collect::<Result<_>>()?,
            // The patch conv (stride = kernel = p, no bias) is a Linear over flattened patches.
            conv1: vb.linear_parts(LinearParts::new(vb.weight_spec("conv1.weight", &[d, 3, p, p])))?,
            class_embedding: vb.tensor("class_embedding", &[d], Init::Std(0.5))?,
            positional_embedding: vb.tensor("positional_embedding", &[c.tokens() + 1, d], Init::Std(0.5))?,
            ln_pre: vb.layernorm("ln_pre", d, eps)?,
        })
    }
}

/// The vision encoder with its weights and activation buffers for up to `capacity` images; its
/// parts ([`Stepwise`]) run over the first `batch`.
pub struct Vit {
    cfg: VisionConfig,
    batch: usize,
    capacity: usize,
    w: Weights<Gpu>,
    /// Normalized images [capacity, 3, S, S]: written each step ([`Vit::write_images`], the
    /// first `batch`).
    images: GpuTensor,
    cols: GpuTensor,
    /// Patch embeddings [B*T, D] (conv1 output).
    patches: GpuTensor,
    /// The residual stream [capacity*(T+1), D]: after the last block, the output tokens.
    x: GpuTensor,
    h: GpuTensor,
    qkv: GpuTensor,
    attn: GpuTensor,
    mlp: GpuTensor,
}

impl Vit {
    /// The encoder alone for `batch` images, its tensors validated in `src` first (vision-only
    /// fixtures and benchmarks; a policy loads it as part of the vision half).
    pub fn load(ctx: &GpuContext, src: &dyn WeightSource, storage: WeightStorage, cfg: &VisionConfig, batch: usize) -> Result<Self> {
        let w = Loader::load_validated(ctx, src, storage, cfg)?;
        Self::new(ctx, w, cfg, batch)
    }

    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, cfg: &VisionConfig, batch: usize) -> Result<Self> {
        Self::with_capacity(ctx, w, cfg, batch, batch)
    }

    /// Buffers for `capacity` images (at least `batch`): [`Vit::record_images`] runs over any
    /// number up to it (a batch of robots' cameras in one pass).
    pub(crate) fn with_capacity(ctx: &GpuContext, w: Weights<Gpu>, cfg: &VisionConfig, batch: usize, capacity: usize) -> Result<Self> {
        let (d, t, sz) = (cfg.width, cfg.tokens(), cfg.image_size);
        let capacity = capacity.max(batch);
        let rows = capacity * (t + 1);
        Ok(Self {
            cfg: cfg.clone(),
            batch,
            capacity,
            w,
            images: ctx.tensor("vit.images", &[capacity, 3, sz, sz])?,
            cols: ctx.tensor("vit.cols", &[capacity * t, 3 * cfg.patch_size * cfg.patch_size])?,
            patches: ctx.tensor("vit.patches", &[capacity * t, d])?,
            x: ctx.tensor("vit.x", &[rows, d])?,
            h: ctx.tensor("vit.h", &[rows, d])?,
            qkv: ctx.tensor("vit.qkv", &[rows, 3 * d])?,
            attn: ctx.tensor("vit.attn", &[rows, d])?,
            mlp: ctx.tensor("vit.mlp", &[rows, cfg.mlp_dim])?,
        })
    }

    pub fn config(&self) -> &VisionConfig {
        &self.cfg
    }

    /// How each matmul weight ended up stored: conv1, then each block's in_proj, out_proj, c_fc,
    /// c_proj (texture-only on the `cpu` tier, see [`crate::ops::texture_only_supported`]).
    pub fn weight_storages(&self) -> Vec<(WeightStorage, Placement)> {
        let blocks = self.w.blocks.iter().flat_map(|b| [&b.in_proj, &b.out_proj, &b.c_fc, &b.c_proj]);
        std::iter::once(&self.w.conv1).chain(blocks).map(|l| (l.storage(), l.placement())).collect()
    }

    /// This step's images, normalized `[B, 3, S, S]` (what
    /// [`CameraPreprocessor::prepare`](crate::preprocess::CameraPreprocessor::prepare) returns).
    pub fn write_images(&self, ctx: &GpuContext, normalized: &[f32]) -> Result<()> {
        let images = self.images.leading(self.batch);
        if normalized.len() != images.numel() {
            return Err(Error::BadInput {
                what: "normalized images".into(),
                message: format!("{} values, expected {:?} = {}", normalized.len(), images.shape, images.numel()),
            });
        }
        ctx.write(&images, normalized)
    }

    /// The normalized images the plans read, all `capacity` of them (a batch copies each
    /// robot's into its place).
    pub(crate) fn images(&self) -> &GpuTensor {
        &self.images
    }

    pub fn rows(&self) -> usize {
        self.batch * (self.cfg.tokens() + 1)
    }

    /// Embedding and every block over the first `n` images (at most `capacity`), under the
    /// stage name `vit`: image i's tokens are rows `i*(T+1)..` of [`Vit::tokens`].
    pub(crate) fn record_images(&self, plan: &mut PlanBuilder, n: usize) -> Result<()> {
        if n == 0 || n > self.capacity {
            return Err(Error::shape("vit", format!("{n} images for buffers of {}", self.capacity)));
        }
        plan.stage("vit");
        self.record_embed(plan, n)?;
        (0..self.w.blocks.len()).try_for_each(|i| self.record_block(plan, i, n))
    }

    /// Patch embedding, class token, positions and `ln_pre` of `n` images (result in `x`).
    fn record_embed(&self, plan: &mut PlanBuilder, n: usize) -> Result<()> {
        let c = &self.cfg;
        let t = c.tokens();
        let (cols, patches) = (self.cols.leading(n * t), self.patches.leading(n * t));
        ops::patchify(plan, &self.images.leading(n), n, c.image_size, c.patch_size, &cols)?;
        ops::matmul(plan, cols.mat(), n * t, &self.w.conv1, patches.mat(), ops::Activation::None, false)?;
        ops::vit_embed(plan, &patches, &self.w.class_embedding, &self.w.positional_embedding, n, &self.h.leading(n * (t + 1)))?;
        ops::layernorm(plan, self.h.mat(), n * (t + 1), &self.w.ln_pre, self.x.mat())
    }

    /// One pre-LN residual block over `n` images: `x += attn(ln_1 x)`, `x += mlp(ln_2 x)`.
    fn record_block(&self, plan: &mut PlanBuilder, i: usize, n: usize) -> Result<()> {
        let c = &self.cfg;
        let b = self.w.blocks.get(i).ok_or_else(|| Error::shape("vit", format!("block {i} of {}", self.w.blocks.len())))?;
        let rows = n * (c.tokens() + 1);
        let act = c.activation()?;
        ops::layernorm(plan, self.x.mat(), rows, &b.ln_1, self.h.mat())?;
        ops::matmul(plan, self.h.mat(), rows, &b.in_proj, self.qkv.mat(), ops::Activation::None, false)?;
        let shape = AttentionShape::fused_qkv(n, c.tokens() + 1, c.heads, c.head_dim());
        ops::attention(plan, &shape, &self.qkv, &self.qkv, None, &self.attn)?;
        ops::matmul(plan, self.attn.mat(), rows, &b.out_proj, self.x.mat(), ops::Activation::None, true)?;
        ops::layernorm(plan, self.x.mat(), rows, &b.ln_2, self.h.mat())?;
        ops::matmul(plan, self.h.mat(), rows, &b.c_fc, self.mlp.mat(), act, false)?;
        ops::matmul(plan, self.mlp.mat(), rows, &b.c_proj, self.x.mat(), ops::Activation::None, true)
    }

    /// The residual stream; see the module doc for where each camera's tokens are.
    pub(crate) fn tokens(&self) -> &GpuTensor {
        &self.x
    }
}

impl Stepwise for Vit {
    fn parts(&self) -> Vec<Part> {
        std::iter::once(Part::VitEmbed).chain((0..self.w.blocks.len()).map(Part::VitBlock)).collect()
    }

    fn record_part(&self, plan: &mut PlanBuilder, part: Part) -> Result<()> {
        match part {
            Part::VitEmbed => self.record_embed(plan, self.batch),
            Part::VitBlock(i) => self.record_block(plan, i, self.batch),
            other => Err(Error::shape("vit", format!("{other:?} is not a part of the ViT"))),
        }
    }

    /// [`Probe::PatchEmbed`], [`Probe::VitStream`], [`Probe::VitTokens`].
    fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>> {
        match probe {
            Probe::PatchEmbed => ctx.read(&self.patches.leading(self.batch * self.cfg.tokens())),
            Probe::VitStream => ctx.read(&self.x.leading(self.rows())),
            Probe::VitTokens => {
                let (d, t) = (self.cfg.width, self.cfg.tokens());
                let x = ctx.read(&self.x.leading(self.rows()))?;
                Ok((0..self.batch).flat_map(|b| x[(b * (t + 1) + 1) * d..(b + 1) * (t + 1) * d].iter().copied()).collect())
            }
            other => Err(other.absent("the ViT")),
        }
    }
}
