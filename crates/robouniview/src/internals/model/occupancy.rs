//! The occupancy decoder of the pre-training (the authors' `occ_head.py`, modules
//! `Upsample2d_3d` and `Decoder_3d`): from the UVFormer's unified view (before the sine position
//! and the alignment layer) to a voxel grid of occupancy and colour over the workspace. Not part
//! of a control step: it runs on demand (`view`), on the last step's unified view.
//!
//! Layers (C = channels, paper 128; z heights, paper 10; X x Y the grid, paper 20 x 20):
//! 1 x 1 conv in -> C*z + BN, viewed as [C, z, X, Y] (channel c * z + k is height k of c);
//! `Conv3d_1` conv3+BN+ReLU, conv3+BN (x1); max-pool 2; `Conv3d_2` C -> 2C -> 2C -> C at half
//! size (ReLU between); trilinear x2 + x1 (x3); `Conv3d_3` two convs + x3 (x4). Decoder:
//! `Conv3d_1` C -> C -> C; trilinear x2; `Conv3d_2` C -> C/2 -> C/2; trilinear x2; `Conv3d_3`
//! C/2 -> C/4 (+ReLU) and a 1 x 1 conv to 4 channels without BN or bias: [4, 4z, 4X, 4Y]. Every
//! BatchNorm (eval mode, eps 1e-5) is folded into its convolution at load.

use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::model::loader::{expected, HasWeights, Kind, Loader, Scope};
use crate::model::reference_points::GridConfig;
use crate::ops::volume::{self, BatchNorm, Conv3d};
use crate::ops::WeightStorage;
use crate::weights::{Init, SafetensorsFile, TensorSpec, WeightSource};

pub const UP_PREFIX: &str = "Upsample2d_3d.";
pub const DECODER_PREFIX: &str = "occ_decoder.";
const BN_EPS: f64 = 1e-5;

/// A predicted voxel grid `[4, Z, X, Y]` (PyTorch's `C x Z x H x W` with H along x, W along y):
/// channel 0 the occupancy logit (trained with a binary cross-entropy on logits, so occupied
/// where > 0), channels 1..=3 r, g, b (regressed toward the point colours / 255).
#[derive(Debug, Clone, PartialEq)]
pub struct Occupancy {
    pub data: Vec<f32>,
    pub z: usize,
    pub x: usize,
    pub y: usize,
    /// The world box the voxels tile: [x_min, y_min, z_min, x_max, y_max, z_max] (metres).
    pub range: [f64; 6],
}

impl Occupancy {
    pub const CHANNELS: usize = 4;

    /// Channel `c` of voxel (z, x, y).
    pub fn get(&self, c: usize, z: usize, x: usize, y: usize) -> f32 {
        self.data[((c * self.z + z) * self.x + x) * self.y + y]
    }

    pub fn occupied(&self, z: usize, x: usize, y: usize) -> bool {
        self.get(0, z, x, y) > 0.0
    }

    /// The predicted colour, clamped to [0, 1].
    pub fn colour(&self, z: usize, x: usize, y: usize) -> [f32; 3] {
        [1, 2, 3].map(|c| {
            let v = self.get(c, z, x, y);
            if v.is_finite() {
                v.clamp(0.0, 1.0)
            } else {
                0.0
            }
        })
    }

    /// Edge lengths of one voxel [dx, dy, dz] (metres).
    pub fn voxel_size(&self) -> [f64; 3] {
        let r = &self.range;
        [(r[3] - r[0]) / self.x as f64, (r[4] - r[1]) / self.y as f64, (r[5] - r[2]) / self.z as f64]
    }

    /// Centre of voxel (z, x, y) in world coordinates [x, y, z].
    pub fn voxel_centre(&self, z: usize, x: usize, y: usize) -> [f64; 3] {
        let d = self.voxel_size();
        let r = &self.range;
        [r[0] + (x as f64 + 0.5) * d[0], r[1] + (y as f64 + 0.5) * d[1], r[2] + (z as f64 + 0.5) * d[2]]
    }
}

/// Sizes of the decoder. Not in the configuration JSON: read from the tensors' shapes
/// ([`OccupancyConfig::from_file`]), so any weight file that holds the decoder can draw it.
#[derive(Debug, Clone, PartialEq)]
pub struct OccupancyConfig {
    /// Width of the unified view's tokens (the ViT width, paper 1024).
    pub in_channels: usize,
    /// 3-D feature channels (paper 128).
    pub channels: usize,
    /// Heights of the first 3-D map (paper 10; the output has 4z).
    pub z: usize,
    /// Output channels (4: occupancy logit, r, g, b).
    pub out_channels: usize,
    /// The unified view's grid [X, Y] and the workspace box it covers.
    pub grid: [usize; 2],
    pub pc_range: [f64; 6],
}

impl OccupancyConfig {
    /// The paper's decoder over a grid.
    pub fn paper(grid: &GridConfig) -> Self {
        Self { in_channels: 1024, channels: 128, z: 10, out_channels: 4, grid: grid.grid, pc_range: grid.pc_range }
    }

    /// The decoder a file holds, sized from its tensors; None when the file has none of it.
    pub fn from_file(f: &SafetensorsFile, grid: &GridConfig) -> Result<Option<Self>> {
        let names = f.names();
        if !names.iter().any(|n| n.starts_with(UP_PREFIX) || n.starts_with(DECODER_PREFIX)) {
            return Ok(None);
        }
        let shape = |name: &str| -> Result<Vec<usize>> { Ok(f.raw(name)?.1) };
        let up = shape(&format!("{UP_PREFIX}Up2d_3d.0.weight"))?;
        let c3 = shape(&format!("{UP_PREFIX}Conv3d_1.0.weight"))?;
        let last = shape(&format!("{DECODER_PREFIX}Conv3d_3.3.weight"))?;
        let (Some(&cz), Some(&cin), Some(&c), Some(&out)) = (up.first(), up.get(1), c3.first(), last.first()) else {
            return Err(Error::Format { path: f.path().into(), message: "occupancy decoder tensors of rank 0".into() });
        };
        if c == 0 || !cz.is_multiple_of(c) {
            return Err(Error::Format {
                path: f.path().into(),
                message: format!("occupancy decoder: {UP_PREFIX}Up2d_3d.0.weight has {cz} outputs, not a multiple of {c} channels"),
            });
        }
        let cfg = Self { in_channels: cin, channels: c, z: cz / c, out_channels: out, grid: grid.grid, pc_range: grid.pc_range };
        cfg.validate()?;
        Ok(Some(cfg))
    }

    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("occupancy decoder: {m}")));
        if self.in_channels == 0 || self.out_channels == 0 || self.channels < 4 || !self.channels.is_multiple_of(4) {
            return bad(format!("{self:?}: channels must be a positive multiple of 4, in and out channels positive"));
        }
        // Max-pool then x2 upsampling must give back the same size for the skip.
        if [self.z, self.grid[0], self.grid[1]].iter().any(|&n| n < 2 || !n.is_multiple_of(2)) {
            return bad(format!("z {} and grid {:?} must be even (max-pool and upsampling round trip)", self.z, self.grid));
        }
        Ok(())
    }

    /// Output [channels, Z, X, Y].
    pub fn output_shape(&self) -> [usize; 4] {
        [self.out_channels, 4 * self.z, 4 * self.grid[0], 4 * self.grid[1]]
    }

    /// Every convolution, in order: (name, BatchNorm name, cin, cout, k, ReLU after).
    fn layers(&self) -> Vec<(String, Option<String>, usize, usize, usize, bool)> {
        let (c, u, d) = (self.channels, UP_PREFIX, DECODER_PREFIX);
        let conv = |m: &str, i: usize, cin: usize, cout: usize, relu: bool| {
            (format!("{m}.{i}"), Some(format!("{m}.{}", i + 1)), cin, cout, 3, relu)
        };
        vec![
            (format!("{u}Up2d_3d.0"), Some(format!("{u}Up2d_3d.1")), self.in_channels, c * self.z, 1, false),
            conv(&format!("{u}Conv3d_1"), 0, c, c, true),
            conv(&format!("{u}Conv3d_1"), 3, c, c, false),
            conv(&format!("{u}Conv3d_2"), 0, c, 2 * c, true),
            conv(&format!("{u}Conv3d_2"), 3, 2 * c, 2 * c, true),
            conv(&format!("{u}Conv3d_2"), 6, 2 * c, c, false),
            conv(&format!("{u}Conv3d_3"), 0, c, c, true),
            conv(&format!("{u}Conv3d_3"), 3, c, c, false),
            conv(&format!("{d}Conv3d_1"), 0, c, c, true),
            conv(&format!("{d}Conv3d_1"), 3, c, c, false),
            conv(&format!("{d}Conv3d_2"), 0, c, c / 2, true),
            conv(&format!("{d}Conv3d_2"), 3, c / 2, c / 2, false),
            conv(&format!("{d}Conv3d_3"), 0, c / 2, c / 4, true),
            (format!("{d}Conv3d_3.3"), None, c / 4, self.out_channels, 1, false),
        ]
    }
}

/// One convolution's tensors as read: the weight and, when the layer has one, its BatchNorm's
/// weight, bias, running mean and running variance (folded into the convolution at upload).
pub(crate) struct ConvWeights<K: Kind> {
    weight: K::Host,
    batch_norm: Option<[K::Host; 4]>,
}

/// Every tensor the decoder reads, under the authors' names (BatchNorm: weight, bias,
/// running_mean, running_var; `num_batches_tracked` is not read).
impl HasWeights for OccupancyConfig {
    type Weights<K: Kind> = Vec<ConvWeights<K>>;

    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Self::Weights<K>> {
        let mut convs = Vec::new();
        for (i, (name, bn, cin, cout, k, _)) in self.layers().into_iter().enumerate() {
            // The first layer is an nn.Conv2d: [cout, cin, 1, 1].
            let shape = if i == 0 { vec![cout, cin, 1, 1] } else { vec![cout, cin, k, k, k] };
            let weight = vb.pp(&name).host("weight", &shape, Init::FanIn(cin * k * k * k))?;
            let batch_norm = match bn {
                Some(bn) => {
                    let b = vb.pp(&bn);
                    Some([
                        b.host("weight", &[cout], Init::One)?,
                        b.host("bias", &[cout], Init::Small)?,
                        b.host("running_mean", &[cout], Init::Small)?,
                        b.host("running_var", &[cout], Init::One)?,
                    ])
                }
                None => None,
            };
            convs.push(ConvWeights { weight, batch_norm });
        }
        Ok(convs)
    }
}

/// Every tensor the decoder reads (the dry run of its weight code).
pub fn tensor_specs(cfg: &OccupancyConfig) -> Result<Vec<TensorSpec>> {
    expected(cfg)
}

/// The decoder on the GPU: folded weights and its activation volumes.
pub struct OccupancyHead {
    pub cfg: OccupancyConfig,
    convs: Vec<(Conv3d, bool)>,
    /// The unified view as a channel-major [in, 1, X, Y] volume.
    uv: GpuTensor,
    /// Activations in order of computation, named as the fixture's `expected.occupancy.*`.
    acts: Vec<(&'static str, GpuTensor)>,
}

/// Intermediate volumes, and which of them the fixture stores (`expected.occupancy.<name>`).
const ACTS: &[(&str, bool)] = &[
    ("up2d_3d", true),
    ("conv3d_1.a", false),
    ("conv3d_1", true),
    ("maxpool", true),
    ("conv3d_2.a", false),
    ("conv3d_2.b", false),
    ("conv3d_2", true),
    ("skip", true),
    ("conv3d_3.a", false),
    ("unified_3d", true),
    ("decoder.conv3d_1.a", false),
    ("decoder.conv3d_1", true),
    ("decoder.up1", false),
    ("decoder.conv3d_2.a", false),
    ("decoder.conv3d_2", true),
    ("decoder.up2", false),
    ("decoder.conv3d_3.a", false),
    ("occupancy", true),
];

impl OccupancyHead {
    /// Validate the decoder's tensors in `src` (every problem at once), fold each BatchNorm into
    /// its convolution and upload.
    pub fn load(ctx: &GpuContext, src: &dyn WeightSource, cfg: &OccupancyConfig) -> Result<Self> {
        cfg.validate()?;
        let weights = Loader::load_validated(ctx, src, WeightStorage::F32, cfg)?;
        let mut convs = Vec::new();
        for ((name, _, cin, cout, k, relu), w) in cfg.layers().into_iter().zip(&weights) {
            let bn_ref = w.batch_norm.as_ref().map(|p| BatchNorm {
                weight: &p[0],
                bias: &p[1],
                running_mean: &p[2],
                running_var: &p[3],
                eps: BN_EPS,
            });
            convs.push((Conv3d::upload(ctx, &name, cout, cin, k, &w.weight, bn_ref.as_ref())?, relu));
        }
        let (c, z, [x, y]) = (cfg.channels, cfg.z, cfg.grid);
        let full = [c, z, x, y];
        let half = [c, z / 2, x / 2, y / 2];
        let up1 = [c, 2 * z, 2 * x, 2 * y];
        let up2 = [c / 2, 4 * z, 4 * x, 4 * y];
        let shapes: Vec<[usize; 4]> = vec![
            [c * z, 1, x, y],
            full,
            full,
            half,
            [2 * c, z / 2, x / 2, y / 2],
            [2 * c, z / 2, x / 2, y / 2],
            half,
            full,
            full,
            full,
            full,
            full,
            up1,
            [c / 2, 2 * z, 2 * x, 2 * y],
            [c / 2, 2 * z, 2 * x, 2 * y],
            up2,
            [c / 4, 4 * z, 4 * x, 4 * y],
            cfg.output_shape(),
        ];
        let mut acts = Vec::new();
        for ((name, _), shape) in ACTS.iter().zip(shapes) {
            acts.push((*name, ctx.tensor(&format!("occupancy.{name}"), &shape)?));
        }
        let uv = ctx.tensor("occupancy.uv", &[cfg.in_channels, 1, x, y])?;
        Ok(Self { cfg: cfg.clone(), convs, uv, acts })
    }

    fn act(&self, name: &str) -> &GpuTensor {
        // Every name used below is in ACTS (a test checks the list against the fixture).
        &self.acts.iter().find(|(n, _)| *n == name).unwrap_or(&self.acts[0]).1
    }

    /// The volumes the fixture checks, after a run: (`expected.occupancy.<name>` or, for the
    /// output, `expected.occupancy`, tensor).
    pub fn checked_outputs(&self) -> Vec<(String, &GpuTensor)> {
        ACTS.iter()
            .zip(&self.acts)
            .filter(|((_, stored), _)| *stored)
            .map(|((name, _), (_, t))| {
                (if *name == "occupancy" { "expected.occupancy".into() } else { format!("expected.occupancy.{name}") }, t)
            })
            .collect()
    }

    /// The whole decoder on `uv_tokens` [X*Y, in] (the UVFormer's `tgt / valid_weight`, query
    /// q = i * Y + j), into the output volume.
    pub fn record(&self, plan: &mut PlanBuilder, uv_tokens: &GpuTensor) -> Result<()> {
        let q = self.cfg.grid[0] * self.cfg.grid[1];
        if uv_tokens.numel() != q * self.cfg.in_channels {
            return Err(Error::shape(
                "occupancy",
                format!("unified view {:?}, expected [{q}, {}] (grid {:?})", uv_tokens.shape, self.cfg.in_channels, self.cfg.grid),
            ));
        }
        plan.stage("occupancy");
        volume::transpose(plan, uv_tokens, q, self.cfg.in_channels, &self.uv)?;
        let conv = |plan: &mut PlanBuilder, i: usize, x: &GpuTensor, res: Option<&GpuTensor>, y: &str| {
            let (c, relu) = &self.convs[i];
            volume::conv3d(plan, x, c, *relu, res, self.act(y))
        };
        // 1x1 conv on the [in, 1, X, Y] map; its [C*z, 1, X, Y] output is the [C, z, X, Y] volume.
        conv(plan, 0, &self.uv, None, "up2d_3d")?;
        let up = self.act("up2d_3d");
        let up_view = GpuTensor { buffer: up.buffer.clone(), shape: self.act("conv3d_1").shape.clone() };
        conv(plan, 1, &up_view, None, "conv3d_1.a")?;
        conv(plan, 2, self.act("conv3d_1.a"), None, "conv3d_1")?;
        volume::max_pool3d(plan, self.act("conv3d_1"), self.act("maxpool"))?;
        conv(plan, 3, self.act("maxpool"), None, "conv3d_2.a")?;
        conv(plan, 4, self.act("conv3d_2.a"), None, "conv3d_2.b")?;
        conv(plan, 5, self.act("conv3d_2.b"), None, "conv3d_2")?;
        volume::upsample_trilinear2x(plan, self.act("conv3d_2"), Some(self.act("conv3d_1")), self.act("skip"))?;
        conv(plan, 6, self.act("skip"), None, "conv3d_3.a")?;
        conv(plan, 7, self.act("conv3d_3.a"), Some(self.act("skip")), "unified_3d")?;
        conv(plan, 8, self.act("unified_3d"), None, "decoder.conv3d_1.a")?;
        conv(plan, 9, self.act("decoder.conv3d_1.a"), None, "decoder.conv3d_1")?;
        volume::upsample_trilinear2x(plan, self.act("decoder.conv3d_1"), None, self.act("decoder.up1"))?;
        conv(plan, 10, self.act("decoder.up1"), None, "decoder.conv3d_2.a")?;
        conv(plan, 11, self.act("decoder.conv3d_2.a"), None, "decoder.conv3d_2")?;
        volume::upsample_trilinear2x(plan, self.act("decoder.conv3d_2"), None, self.act("decoder.up2"))?;
        conv(plan, 12, self.act("decoder.up2"), None, "decoder.conv3d_3.a")?;
        conv(plan, 13, self.act("decoder.conv3d_3.a"), None, "occupancy")
    }

    /// The output volume (valid after a recorded plan ran).
    pub fn output(&self) -> &GpuTensor {
        self.act("occupancy")
    }

    /// Record, run and read back the prediction for `uv_tokens` (on demand: builds its plan
    /// each call; not for the control loop).
    pub fn run(&self, ctx: &GpuContext, uv_tokens: &GpuTensor) -> Result<Occupancy> {
        let mut plan = PlanBuilder::new(ctx);
        self.record(&mut plan, uv_tokens)?;
        plan.finish()?.run(ctx)?;
        let data = ctx.read(self.output())?;
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(Error::NonFinite { name: format!("occupancy output (value {i}; check the decoder's weights)") });
        }
        let [_, z, x, y] = self.cfg.output_shape();
        Ok(Occupancy { data, z, x, y, range: self.cfg.pc_range })
    }
}
