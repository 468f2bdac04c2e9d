//! UVFormer (docs/model.md §4): 400 unified-view queries attend, through deformable attention, to both
//! cameras' ViT tokens at the pixels where each query's 3-D pillar points project (computed per
//! step from the calibration, `reference_points.rs`). Output: `alignment_layer(tgt / valid_weight
//! + sine_pos)`, 400 tokens, written into the first rows of the media buffer.

use super::reference_points::GridConfig;
use super::Loader;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::deform::DeformShape;
use crate::ops::layernorm::LayerNormW;
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, Linear};
use crate::weights::{Init, TensorSpec};

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct UvFormerConfig {
    pub layers: usize,
    pub heads: usize,
    pub points: usize,
    pub z_anchors: usize,
    pub grid: [usize; 2],
    pub pc_range: [f64; 6],
    pub voxel: [f64; 3],
}

impl Default for UvFormerConfig {
    fn default() -> Self {
        let g = GridConfig::default();
        Self { layers: 2, heads: 8, points: 4, z_anchors: g.z_anchors, grid: g.grid, pc_range: g.pc_range, voxel: g.voxel }
    }
}

impl UvFormerConfig {
    pub fn grid_config(&self) -> GridConfig {
        GridConfig { grid: self.grid, pc_range: self.pc_range, voxel: self.voxel, z_anchors: self.z_anchors }
    }
    pub fn queries(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
    pub fn validate(&self, width: usize) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("uvformer: {m}")));
        if self.heads == 0 || !width.is_multiple_of(4 * self.heads) {
            return bad(format!("width {width} must be divisible by 4 * heads ({})", self.heads));
        }
        if self.layers == 0 || self.points == 0 || self.z_anchors == 0 || self.grid.contains(&0) {
            return bad("layers, points, z_anchors and grid must be positive".into());
        }
        if self.voxel.iter().chain(self.pc_range.iter()).any(|v| !v.is_finite()) {
            return bad("pc_range and voxel must be finite".into());
        }
        Ok(())
    }
}

pub const CAMERAS: usize = 2;

/// DETR's PositionEmbeddingSine(num_pos_feats = width/2, temperature 10000, normalize=True,
/// scale 2pi) on an h x w map (all ones): `[h*w, width]`, channels [pos_y | pos_x], each
/// interleaved sin, cos. Computed in f32 in the order PyTorch does it.
pub fn sine_position(h: usize, w: usize, width: usize) -> Vec<f32> {
    let npf = width / 2;
    let eps = 1e-6f32;
    let scale = 2.0 * std::f32::consts::PI;
    let dim_t: Vec<f32> = (0..npf).map(|i| 10000f32.powf((2 * (i / 2)) as f32 / npf as f32)).collect();
    let mut out = vec![0f32; h * w * width];
    for y in 0..h {
        for x in 0..w {
            // cumsum of ones: y+1, x+1; normalized by the last value (h, w).
            let ey = (y as f32 + 1.0) / (h as f32 + eps) * scale;
            let ex = (x as f32 + 1.0) / (w as f32 + eps) * scale;
            let row = &mut out[(y * w + x) * width..(y * w + x + 1) * width];
            for i in 0..npf {
                let (py, px) = (ey / dim_t[i], ex / dim_t[i]);
                // stack(sin of even, cos of odd) interleaves: channel i is sin if i even else cos.
                row[i] = if i % 2 == 0 { py.sin() } else { py.cos() };
                row[npf + i] = if i % 2 == 0 { px.sin() } else { px.cos() };
            }
        }
    }
    out
}

struct Layer {
    q_proj: Linear,
    k_proj: Linear,
    v_proj: Linear,
    out_proj: Linear,
    norm2: LayerNormW,
    sampling_offsets: Linear,
    attention_weights: Linear,
    value_proj: Linear,
    output_proj: Linear,
}

fn lin(name: &str, n: usize, k: usize) -> [TensorSpec; 2] {
    TensorSpec::linear(name, n, k)
}

pub const PREFIX: &str = "uvformer.";

fn layer_specs(c: &UvFormerConfig, width: usize, i: usize) -> Vec<[TensorSpec; 2]> {
    let levels = c.z_anchors * CAMERAS;
    let p = |s: &str| format!("{PREFIX}decoder.layers.{i}.{s}");
    let hlp = c.heads * levels * c.points;
    vec![
        lin(&p("self_attn.q_proj"), width, width),
        lin(&p("self_attn.k_proj"), width, width),
        lin(&p("self_attn.v_proj"), width, width),
        lin(&p("self_attn.out_proj"), width, width),
        TensorSpec::layernorm(&p("norm2"), width),
        lin(&p("cross_attn.sampling_offsets"), hlp * 2, width),
        lin(&p("cross_attn.attention_weights"), hlp, width),
        lin(&p("cross_attn.value_proj"), width, width),
        lin(&p("cross_attn.output_proj"), width, width),
    ]
}

fn query_spec(c: &UvFormerConfig, width: usize) -> TensorSpec {
    TensorSpec::new(format!("{PREFIX}query_embed.weight"), &[c.queries(), 2 * width], Init::Std(1.0))
}

fn alignment_spec(width: usize) -> [TensorSpec; 2] {
    lin("alignment_layer", width, width)
}

pub fn tensor_specs(c: &UvFormerConfig, width: usize) -> Vec<TensorSpec> {
    let mut v = vec![query_spec(c, width)];
    for i in 0..c.layers {
        v.extend(layer_specs(c, width, i).into_iter().flatten());
    }
    v.extend(alignment_spec(width));
    v
}

pub struct UvFormer {
    pub cfg: UvFormerConfig,
    width: usize,
    grid: usize,
    query_pos: GpuTensor,
    tgt_init: GpuTensor,
    layers: Vec<Layer>,
    alignment: Linear,
    sine_pos: GpuTensor,
    /// Per step: reference points `[Q, L, 2]` and valid counts `[Q]`.
    pub ref_points: GpuTensor,
    pub valid_weight: GpuTensor,
    qk_in: GpuTensor,
    q: GpuTensor,
    k: GpuTensor,
    v: GpuTensor,
    cosformer: ops::cosformer::Cosformer,
    attn: GpuTensor,
    sum: GpuTensor,
    value: GpuTensor,
    offsets: GpuTensor,
    logits: GpuTensor,
    sampled: GpuTensor,
    /// Layer outputs, alternating; `out(i)` is layer i's.
    outs: [GpuTensor; 2],
    /// After the division by valid_weight: `[Q, C]`.
    pub tgt_out: GpuTensor,
    with_pos: GpuTensor,
}

impl UvFormer {
    /// `grid`: side of each camera's ViT token map; `width`: the ViT width (= UVFormer width).
    pub fn load(ctx: &GpuContext, loader: &Loader, c: &UvFormerConfig, width: usize, grid: usize) -> Result<Self> {
        c.validate(width)?;
        let qn = c.queries();
        let qe = loader.src.load(&query_spec(c, width))?;
        let mut pos = Vec::with_capacity(qn * width);
        let mut tgt = Vec::with_capacity(qn * width);
        for row in qe.chunks(2 * width) {
            pos.extend_from_slice(&row[..width]);
            tgt.extend_from_slice(&row[width..]);
        }
        let mut layers = Vec::new();
        for i in 0..c.layers {
            let s = layer_specs(c, width, i);
            let l = |j: usize| loader.linear(&s[j][0], Some(&s[j][1]));
            layers.push(Layer {
                q_proj: l(0)?,
                k_proj: l(1)?,
                v_proj: l(2)?,
                out_proj: l(3)?,
                norm2: loader.layernorm(&s[4][0], Some(&s[4][1]), 1e-5)?,
                sampling_offsets: l(5)?,
                attention_weights: l(6)?,
                value_proj: l(7)?,
                output_proj: l(8)?,
            });
        }
        let a = alignment_spec(width);
        let levels = c.z_anchors * CAMERAS;
        let hlp = c.heads * levels * c.points;
        let t = |name: &str, shape: &[usize]| ctx.tensor(name, shape);
        Ok(Self {
            cfg: c.clone(),
            width,
            grid,
            query_pos: ctx.upload("uvformer.query_pos", &[qn, width], &pos)?,
            tgt_init: ctx.upload("uvformer.tgt", &[qn, width], &tgt)?,
            layers,
            alignment: loader.linear(&a[0], Some(&a[1]))?,
            sine_pos: ctx.upload("uvformer.sine_pos", &[qn, width], &sine_position(c.grid[0], c.grid[1], width))?,
            ref_points: t("uvformer.ref_points", &[qn, levels, 2])?,
            valid_weight: t("uvformer.valid_weight", &[qn])?,
            qk_in: t("uvformer.qk_in", &[qn, width])?,
            q: t("uvformer.q", &[qn, width])?,
            k: t("uvformer.k", &[qn, width])?,
            v: t("uvformer.v", &[qn, width])?,
            cosformer: ops::cosformer::Cosformer::new(ctx, qn, c.heads, width / c.heads)?,
            attn: t("uvformer.attn", &[qn, width])?,
            sum: t("uvformer.sum", &[qn, width])?,
            value: t("uvformer.value", &[CAMERAS * grid * grid, width])?,
            offsets: t("uvformer.offsets", &[qn, hlp * 2])?,
            logits: t("uvformer.logits", &[qn, hlp])?,
            sampled: t("uvformer.sampled", &[qn, width])?,
            outs: [t("uvformer.out0", &[qn, width])?, t("uvformer.out1", &[qn, width])?],
            tgt_out: t("uvformer.tgt_out", &[qn, width])?,
            with_pos: t("uvformer.with_pos", &[qn, width])?,
        })
    }

    /// Layer i's output tensor (valid after recording layer i).
    pub fn layer_output(&self, i: usize) -> &GpuTensor {
        &self.outs[i % 2]
    }

    /// One decoder layer. `cam_tokens[c]`: camera c's G*G ViT tokens as a matrix view.
    pub fn record_layer(&self, plan: &mut PlanBuilder, i: usize, cam_tokens: [MatView; CAMERAS]) -> Result<()> {
        let c = &self.cfg;
        let l = &self.layers[i];
        let qn = c.queries();
        let tgt_in = if i == 0 { &self.tgt_init } else { &self.outs[(i - 1) % 2] };
        let out = &self.outs[i % 2];
        // 1. cosFormer self-attention, post-norm: out = norm2(tgt + attn(q = k = tgt + pos, v = tgt)).
        ops::add(plan, tgt_in, &self.query_pos, &self.qk_in)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.q_proj, self.q.mat(), Activation::Relu, false)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.k_proj, self.k.mat(), Activation::Relu, false)?;
        ops::matmul(plan, tgt_in.mat(), qn, &l.v_proj, self.v.mat(), Activation::None, false)?;
        self.cosformer.record(plan, &self.q, &self.k, &self.v, &self.attn)?;
        ops::matmul(plan, self.attn.mat(), qn, &l.out_proj, self.sum.mat(), Activation::None, false)?;
        // q and k are computed, so qk_in is free to hold the residual sum.
        ops::add(plan, tgt_in, &self.sum, &self.qk_in)?;
        ops::layernorm(plan, self.qk_in.mat(), qn, &l.norm2, out.mat())?;
        // 2. Deformable cross-attention into both cameras, residual, no norm.
        ops::add(plan, out, &self.query_pos, &self.qk_in)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.sampling_offsets, self.offsets.mat(), Activation::None, false)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.attention_weights, self.logits.mat(), Activation::None, false)?;
        let gg = self.grid * self.grid;
        for (ci, tokens) in cam_tokens.iter().enumerate() {
            let dst = MatView { t: &self.value, offset: ci * gg * self.width, ld: self.width };
            ops::matmul(plan, *tokens, gg, &l.value_proj, dst, Activation::None, false)?;
        }
        let shape =
            DeformShape { queries: qn, heads: c.heads, levels: c.z_anchors * CAMERAS, points: c.points, cams: CAMERAS, grid: self.grid };
        ops::deform::ms_deform_attn(plan, &shape, &self.value, &self.offsets, &self.logits, &self.ref_points, &self.sampled)?;
        ops::matmul(plan, self.sampled.mat(), qn, &l.output_proj, out.mat(), Activation::None, true)
    }

    /// Division by valid_weight, sine position, alignment layer into `dst` (400 rows).
    pub fn record_output(&self, plan: &mut PlanBuilder, dst: MatView) -> Result<()> {
        let last = self.layer_output(self.layers.len() - 1);
        ops::scale_rows(plan, last, &self.valid_weight, &self.tgt_out)?;
        ops::add(plan, &self.tgt_out, &self.sine_pos, &self.with_pos)?;
        ops::matmul(plan, self.with_pos.mat(), self.cfg.queries(), &self.alignment, dst, Activation::None, false)
    }

    pub fn record(&self, plan: &mut PlanBuilder, cam_tokens: [MatView; CAMERAS], dst: MatView) -> Result<()> {
        for i in 0..self.layers.len() {
            self.record_layer(plan, i, cam_tokens)?;
        }
        self.record_output(plan, dst)
    }

    pub fn sine_pos(&self) -> &GpuTensor {
        &self.sine_pos
    }
}
