//! UVFormer (docs/model.md §4): 400 unified-view queries attend, through deformable attention, to both
//! cameras' ViT tokens at the pixels where each query's 3-D pillar points project (computed per
//! step from the calibration, `reference_points.rs`). Output: `alignment_layer(tgt / valid_weight
//! + sine_pos)`, 400 tokens, written into the first rows of the media buffer.

use super::config::{check_box, Bounds, METRES};
use super::loader::{Gpu, Kind, Scope};
use super::probe::Probe;
use super::reference_points::GridConfig;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::deform::DeformShape;
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation};
use crate::weights::Init;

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
    /// Within the bounds below, consistent with the ViT `width` and with its own grid: `grid` and
    /// `z_anchors` are `round((max - min) / voxel)` of `pc_range`, as the authors derive them.
    pub fn validate(&self, width: usize) -> Result<()> {
        UV_LAYERS.check("uvformer.layers", self.layers)?;
        UV_HEADS.check("uvformer.heads", self.heads)?;
        UV_POINTS.check("uvformer.points", self.points)?;
        Z_ANCHORS.check("uvformer.z_anchors", self.z_anchors)?;
        UV_GRID.check("uvformer.grid[0]", self.grid[0])?;
        UV_GRID.check("uvformer.grid[1]", self.grid[1])?;
        if !width.is_multiple_of(4 * self.heads) {
            return Err(Error::Config(format!(
                "uvformer: `vision.width` = {width} must be divisible by 4 * `uvformer.heads` = {}",
                4 * self.heads
            )));
        }
        check_box("uvformer.pc_range", &self.pc_range)?;
        for (i, v) in self.voxel.iter().enumerate() {
            METRES.check(&format!("uvformer.voxel[{i}]"), *v)?;
            if !(*v > 0.0) {
                return Err(Error::Config(format!("`uvformer.voxel[{i}]` = {v} must be positive")));
            }
        }
        let counts = [("uvformer.grid[0]", self.grid[0]), ("uvformer.grid[1]", self.grid[1]), ("uvformer.z_anchors", self.z_anchors)];
        for (axis, (field, n)) in counts.into_iter().enumerate() {
            let derived = ((self.pc_range[axis + 3] - self.pc_range[axis]) / self.voxel[axis]).round();
            if derived != n as f64 {
                return Err(Error::Config(format!(
                    "`{field}` = {n} but `uvformer.pc_range` and `uvformer.voxel` give round(({} - {}) / {}) = {derived}",
                    self.pc_range[axis + 3],
                    self.pc_range[axis],
                    self.voxel[axis]
                )));
            }
        }
        Ok(())
    }
}

/// UVFormer decoder layers (paper 2).
pub const UV_LAYERS: Bounds<usize> = Bounds::new(1, 16);
/// Heads of cosFormer and deformable attention (paper 8).
pub const UV_HEADS: Bounds<usize> = Bounds::new(1, 64);
/// Sampling points per head and level (paper 4).
pub const UV_POINTS: Bounds<usize> = Bounds::new(1, 16);
/// z anchors per pillar (paper 5).
pub const Z_ANCHORS: Bounds<usize> = Bounds::new(1, 32);
/// Queries per side of the unified view (paper 20 x 20): at most 4096 queries.
pub const UV_GRID: Bounds<usize> = Bounds::new(1, 64);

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

struct Layer<K: Kind> {
    q_proj: K::Linear,
    k_proj: K::Linear,
    v_proj: K::Linear,
    out_proj: K::Linear,
    norm2: K::Norm,
    sampling_offsets: K::Linear,
    attention_weights: K::Linear,
    value_proj: K::Linear,
    output_proj: K::Linear,
}

pub(crate) struct Weights<K: Kind> {
    /// `[Q, 2C]`: columns 0..C are `query_pos`, C..2C the initial `tgt` (split at load).
    query_embed: K::Host,
    layers: Vec<Layer<K>>,
    alignment: K::Linear,
}

/// The UVFormer's tensors (`uvformer.*`, and `alignment_layer` at the top level). The unused
/// `norm1`, `norm3`, `linear1`, `linear2` and level embeddings are not read.
pub(crate) fn weights<K: Kind>(vb: &Scope<K>, c: &UvFormerConfig, width: usize) -> Result<Weights<K>> {
    c.validate(width)?;
    let hlp = c.heads * c.z_anchors * CAMERAS * c.points;
    let uv = vb.pp("uvformer");
    let layer = |i: usize| -> Result<Layer<K>> {
        let l = uv.pp("decoder.layers").pp(i);
        Ok(Layer {
            q_proj: l.linear("self_attn.q_proj", width, width)?,
            k_proj: l.linear("self_attn.k_proj", width, width)?,
            v_proj: l.linear("self_attn.v_proj", width, width)?,
            out_proj: l.linear("self_attn.out_proj", width, width)?,
            norm2: l.layernorm("norm2", width, 1e-5)?,
            sampling_offsets: l.linear("cross_attn.sampling_offsets", hlp * 2, width)?,
            attention_weights: l.linear("cross_attn.attention_weights", hlp, width)?,
            value_proj: l.linear("cross_attn.value_proj", width, width)?,
            output_proj: l.linear("cross_attn.output_proj", width, width)?,
        })
    };
    Ok(Weights {
        query_embed: uv.host("query_embed.weight", &[c.queries(), 2 * width], Init::Std(1.0))?,
        layers: (0..c.layers).map(layer).collect::<Result<_>>()?,
        alignment: vb.linear("alignment_layer", width, width)?,
    })
}

pub(crate) struct UvFormer {
    cfg: UvFormerConfig,
    width: usize,
    grid: usize,
    query_pos: GpuTensor,
    tgt_init: GpuTensor,
    layers: Vec<Layer<Gpu>>,
    alignment: ops::Linear,
    sine_pos: GpuTensor,
    /// Per step: reference points `[Q, L, 2]` and valid counts `[Q]`.
    ref_points: GpuTensor,
    valid_weight: GpuTensor,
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
    tgt_out: GpuTensor,
    with_pos: GpuTensor,
}

impl UvFormer {
    /// `tgt / valid_weight` `[X*Y, D]` of the last run (before the sine positions and the
    /// alignment layer).
    pub(crate) fn unified_view(&self) -> &GpuTensor {
        &self.tgt_out
    }

    /// `grid`: side of each camera's ViT token map; `width`: the ViT width (= UVFormer width).
    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, c: &UvFormerConfig, width: usize, grid: usize) -> Result<Self> {
        let qn = c.queries();
        let mut pos = Vec::with_capacity(qn * width);
        let mut tgt = Vec::with_capacity(qn * width);
        for row in w.query_embed.chunks(2 * width) {
            pos.extend_from_slice(&row[..width]);
            tgt.extend_from_slice(&row[width..]);
        }
        drop(w.query_embed);
        let levels = c.z_anchors * CAMERAS;
        let hlp = c.heads * levels * c.points;
        let t = |name: &str, shape: &[usize]| ctx.tensor(name, shape);
        Ok(Self {
            cfg: c.clone(),
            width,
            grid,
            query_pos: ctx.upload("uvformer.query_pos", &[qn, width], &pos)?,
            tgt_init: ctx.upload("uvformer.tgt", &[qn, width], &tgt)?,
            layers: w.layers,
            alignment: w.alignment,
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

    pub(crate) fn config(&self) -> &UvFormerConfig {
        &self.cfg
    }

    pub(crate) fn layer_count(&self) -> usize {
        self.layers.len()
    }

    /// This step's reference points `[Q, L, 2]` and valid counts `[Q]`.
    pub(crate) fn write_reference_points(&self, ctx: &GpuContext, points: &[f32], valid_weight: &[f32]) -> Result<()> {
        ctx.write(&self.ref_points, points)?;
        ctx.write(&self.valid_weight, valid_weight)
    }

    /// The reference points and valid weights the plan reads (a batch copies each robot's into them).
    pub(crate) fn reference_buffers(&self) -> [&GpuTensor; 2] {
        [&self.ref_points, &self.valid_weight]
    }

    /// Layer i's output tensor (valid after recording layer i).
    fn layer_output(&self, i: usize) -> &GpuTensor {
        &self.outs[i % 2]
    }

    fn layer(&self, i: usize) -> Result<&Layer<Gpu>> {
        self.layers.get(i).ok_or_else(|| Error::shape("uvformer", format!("layer {i} of {}", self.layers.len())))
    }

    /// Layer i's first half, cosFormer self-attention, post-norm:
    /// out = norm2(tgt + attn(q = k = tgt + pos, v = tgt)).
    pub(crate) fn record_self_attention(&self, plan: &mut PlanBuilder, i: usize) -> Result<()> {
        let l = self.layer(i)?;
        let qn = self.cfg.queries();
        let tgt_in = if i == 0 { &self.tgt_init } else { &self.outs[(i - 1) % 2] };
        let out = &self.outs[i % 2];
        ops::add(plan, tgt_in, &self.query_pos, &self.qk_in)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.q_proj, self.q.mat(), Activation::Relu, false)?;
        ops::matmul(plan, self.qk_in.mat(), qn, &l.k_proj, self.k.mat(), Activation::Relu, false)?;
        ops::matmul(plan, tgt_in.mat(), qn, &l.v_proj, self.v.mat(), Activation::None, false)?;
        self.cosformer.record(plan, &self.q, &self.k, &self.v, &self.attn)?;
        ops::matmul(plan, self.attn.mat(), qn, &l.out_proj, self.sum.mat(), Activation::None, false)?;
        // q and k are computed, so qk_in is free to hold the residual sum.
        ops::add(plan, tgt_in, &self.sum, &self.qk_in)?;
        ops::layernorm(plan, self.qk_in.mat(), qn, &l.norm2, out.mat())
    }

    /// Layer i's second half: deformable cross-attention into both cameras, residual, no norm.
    /// `cam_tokens[c]`: camera c's G*G ViT tokens as a matrix view.
    pub(crate) fn record_cross_attention(&self, plan: &mut PlanBuilder, i: usize, cam_tokens: [MatView; CAMERAS]) -> Result<()> {
        let c = &self.cfg;
        let l = self.layer(i)?;
        let qn = c.queries();
        let out = &self.outs[i % 2];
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
    pub(crate) fn record_output(&self, plan: &mut PlanBuilder, dst: MatView) -> Result<()> {
        let last = self.layer_output(self.layers.len().saturating_sub(1));
        ops::scale_rows(plan, last, &self.valid_weight, &self.tgt_out)?;
        ops::add(plan, &self.tgt_out, &self.sine_pos, &self.with_pos)?;
        ops::matmul(plan, self.with_pos.mat(), self.cfg.queries(), &self.alignment, dst, Activation::None, false)
    }

    /// [`Probe::RefPoints`], [`Probe::UvLayer`], [`Probe::UvDivided`], [`Probe::SinePos`].
    pub(crate) fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>> {
        match probe {
            Probe::RefPoints => ctx.read(&self.ref_points),
            Probe::UvLayer(i) if i < self.layers.len() => ctx.read(self.layer_output(i)),
            Probe::UvDivided => ctx.read(&self.tgt_out),
            Probe::SinePos => ctx.read(&self.sine_pos),
            other => Err(other.absent("the UVFormer")),
        }
    }
}
