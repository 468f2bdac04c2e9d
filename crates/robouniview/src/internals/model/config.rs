//! Model configuration: travels as JSON in the weight file's metadata (`docs/weights.md`).
//! Every field defaults to the paper model, `{}` is the paper configuration, and every field has
//! bounds ([`Bounds`]) checked before anything is allocated.

use serde::{Deserialize, Serialize};

use super::decoder::DecoderConfig;
use super::perceiver::PerceiverConfig;
use super::policy_head::PolicyConfig;
use super::uvformer::UvFormerConfig;
use crate::error::{Error, Result};
use crate::ops::Activation;
use crate::preprocess::CameraPreprocessor;
use crate::weights::SafetensorsFile;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct VisionConfig {
    pub image_size: usize,
    pub patch_size: usize,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_dim: usize,
    /// "quick_gelu" (OpenAI CLIP weights) or "gelu" (exact erf GELU).
    pub act: String,
    pub ln_eps: f64,
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

impl Default for VisionConfig {
    fn default() -> Self {
        Self {
            image_size: 224,
            patch_size: 14,
            width: 1024,
            layers: 24,
            heads: 16,
            mlp_dim: 4096,
            act: "quick_gelu".into(),
            ln_eps: 1e-5,
            mean: [0.48145466, 0.4578275, 0.40821073],
            std: [0.26862954, 0.261_302_6, 0.275_777_1],
        }
    }
}

impl VisionConfig {
    pub fn grid(&self) -> usize {
        self.image_size / self.patch_size
    }
    pub fn tokens(&self) -> usize {
        self.grid() * self.grid()
    }
    pub fn head_dim(&self) -> usize {
        self.width / self.heads.max(1)
    }
    /// Resize + normalisation of `cameras` images into this encoder's input.
    pub fn preprocessor(&self, cameras: usize) -> CameraPreprocessor {
        CameraPreprocessor::new(cameras, self.image_size, self.mean, self.std)
    }
    pub fn activation(&self) -> Result<Activation> {
        match self.act.as_str() {
            "quick_gelu" => Ok(Activation::QuickGelu),
            "gelu" => Ok(Activation::Gelu),
            other => Err(Error::Config(format!("vision.act `{other}` (use quick_gelu or gelu)"))),
        }
    }
    pub fn validate(&self) -> Result<()> {
        IMAGE_SIZE.check("vision.image_size", self.image_size)?;
        PATCH_SIZE.check("vision.patch_size", self.patch_size)?;
        if !self.image_size.is_multiple_of(self.patch_size) {
            return Err(Error::Config(format!(
                "`vision.image_size` = {} is not a multiple of `vision.patch_size` = {}",
                self.image_size, self.patch_size
            )));
        }
        VIT_GRID.check("vision.image_size / vision.patch_size", self.grid())?;
        WIDTH.check("vision.width", self.width)?;
        LAYERS.check("vision.layers", self.layers)?;
        HEADS.check("vision.heads", self.heads)?;
        check_heads("vision", self.width, "width", self.heads)?;
        FF_WIDTH.check("vision.mlp_dim", self.mlp_dim)?;
        LN_EPS.check("vision.ln_eps", self.ln_eps)?;
        for c in 0..3 {
            PIXEL_MEAN.check(&format!("vision.mean[{c}]"), self.mean[c] as f64)?;
            PIXEL_STD.check(&format!("vision.std[{c}]"), self.std[c] as f64)?;
        }
        self.activation().map(|_| ())
    }
}

/// Inclusive bounds of a configuration field: generous (the paper model fits inside with a wide
/// margin) and checked before anything is allocated, so a hostile or mistyped file cannot ask
/// for terabytes, overflow a shape product or divide by zero. Listed in docs/weights.md
/// ("Bounds"), which `tests/it/config_bounds.rs` checks against these constants.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds<T> {
    pub min: T,
    pub max: T,
}

impl<T> Bounds<T> {
    pub const fn new(min: T, max: T) -> Self {
        Self { min, max }
    }
}

impl Bounds<usize> {
    /// `value` of `field` within the bounds, or an error naming the field, the value and the bounds.
    pub fn check(&self, field: &str, value: usize) -> Result<()> {
        if value < self.min || value > self.max {
            return Err(out_of_bounds(field, &value.to_string(), &self.describe()));
        }
        Ok(())
    }

    /// The bounds as docs/weights.md writes them: `min..=max`.
    pub fn describe(&self) -> String {
        format!("{}..={}", self.min, self.max)
    }
}

impl Bounds<f64> {
    /// A finite `value` of `field` within the bounds, or an error naming the field, the value and
    /// the bounds (NaN and infinities are outside every bound).
    pub fn check(&self, field: &str, value: f64) -> Result<()> {
        if !(value >= self.min && value <= self.max) {
            return Err(out_of_bounds(field, &real(value), &self.describe()));
        }
        Ok(())
    }

    /// The bounds as docs/weights.md writes them: `[min, max]`.
    pub fn describe(&self) -> String {
        format!("[{}, {}]", real(self.min), real(self.max))
    }
}

/// A real as people write it: plain between 1e-4 and 1e6, else with an exponent.
fn real(v: f64) -> String {
    if v == 0.0 || (1e-4..1e6).contains(&v.abs()) || !v.is_finite() {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

fn out_of_bounds(field: &str, value: &str, bounds: &str) -> Error {
    Error::Config(format!("`{field}` = {value} is outside its bounds {bounds} (docs/weights.md, \"Bounds\")"))
}

/// `width` splits into `heads` heads whose width is a multiple of 4 and at most 128 (the
/// attention kernels read vec4 rows and keep a head in registers).
pub(crate) fn check_heads(section: &str, width: usize, width_name: &str, heads: usize) -> Result<()> {
    let bad = |m: String| Err(Error::Config(format!("{section}: {m}")));
    if heads == 0 || !width.is_multiple_of(heads) {
        return bad(format!("`{width_name}` = {width} is not divisible by `heads` = {heads}"));
    }
    let hd = width / heads;
    if hd == 0 || !hd.is_multiple_of(4) || hd > 128 {
        return bad(format!(
            "the head width `{width_name}` / `heads` = {width} / {heads} = {hd} must be a positive multiple of 4, at most 128"
        ));
    }
    Ok(())
}

/// Image sides: the ViT input, PETR's camera (paper 224, 84).
pub const IMAGE_SIZE: Bounds<usize> = Bounds::new(1, 1024);
/// ViT patch side (paper 14).
pub const PATCH_SIZE: Bounds<usize> = Bounds::new(1, 64);
/// ViT token grid side `image_size / patch_size` (paper 16): at most 4096 tokens per camera.
pub const VIT_GRID: Bounds<usize> = Bounds::new(1, 64);
/// Model widths: ViT / media, decoder, LSTM, MLP heads (paper 1024, 2048, 1024, 1024).
pub const WIDTH: Bounds<usize> = Bounds::new(1, 8192);
/// Feed-forward inner widths (ViT `mlp_dim`, PETR `hidden`; paper 4096).
pub const FF_WIDTH: Bounds<usize> = Bounds::new(1, 32768);
/// Layer counts of the ViT, the perceiver and the decoder (paper 24, 6, 24).
pub const LAYERS: Bounds<usize> = Bounds::new(1, 64);
/// Attention heads of the ViT and the decoder (paper 16, 16).
pub const HEADS: Bounds<usize> = Bounds::new(1, 128);
/// Feed-forward multipliers (`ff_mult`, `mlp_ratio`, `cross_ff_mult`; paper 4).
pub const FF_MULT: Bounds<usize> = Bounds::new(1, 16);
/// LayerNorm epsilon (paper 1e-5): positive, so a constant row cannot divide by zero.
pub const LN_EPS: Bounds<f64> = Bounds::new(1e-12, 0.1);
/// CLIP normalisation of pixels in [0, 1] (paper mean 0.40..0.48, std 0.26..0.28).
pub const PIXEL_MEAN: Bounds<f64> = Bounds::new(0.0, 1.0);
pub const PIXEL_STD: Bounds<f64> = Bounds::new(1e-3, 1e3);
/// Lengths in metres (`pc_range`, `voxel`, `petr.range`, `petr.depths`): a robot's workspace.
pub const METRES: Bounds<f64> = Bounds::new(-100.0, 100.0);
/// PETR depths (paper 4).
pub const PETR_DEPTHS: Bounds<usize> = Bounds::new(1, 16);
/// PETR field of view in degrees (paper 75), exclusive of 0 and 180.
pub const FOV_DEG: Bounds<f64> = Bounds::new(1e-3, 179.0);
/// Camera image sides of the validity test (paper 200 x 200, 84 x 84).
pub const CAMERA_SIZE: Bounds<usize> = Bounds::new(1, 8192);

/// PETR 3-D position embedding of the gripper camera (docs/model.md §5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PetrConfig {
    /// Depths (metres, camera frame) at which every pixel is deprojected.
    pub depths: Vec<f64>,
    /// Normalisation range [x_min, y_min, z_min, x_max, y_max, z_max] in the camera frame.
    pub range: [f64; 6],
    /// Hidden width of `position_encoder` (paper 4096).
    pub hidden: usize,
    /// The camera the embedding is computed for. The authors' PETR hard-codes an 84 x 84 image
    /// with a 75 degree field of view and the identity pose (`petr.py`), whatever the gripper
    /// calibration says, so the embedding is a constant of the model; these reproduce that.
    pub image_size: usize,
    pub fov_deg: f64,
}

impl Default for PetrConfig {
    fn default() -> Self {
        Self {
            depths: vec![0.05, 0.10, 0.15, 0.20],
            range: [-0.2, -0.2, -0.05, 0.2, 0.2, 0.3],
            hidden: 4096,
            image_size: 84,
            fov_deg: 75.0,
        }
    }
}

impl PetrConfig {
    pub fn validate(&self) -> Result<()> {
        PETR_DEPTHS.check("petr.depths (count)", self.depths.len())?;
        for (i, d) in self.depths.iter().enumerate() {
            METRES.check(&format!("petr.depths[{i}]"), *d)?;
            if !(*d > 0.0) {
                return Err(Error::Config(format!("`petr.depths[{i}]` = {d} must be positive (metres in front of the camera)")));
            }
        }
        check_box("petr.range", &self.range)?;
        FF_WIDTH.check("petr.hidden", self.hidden)?;
        IMAGE_SIZE.check("petr.image_size", self.image_size)?;
        FOV_DEG.check("petr.fov_deg", self.fov_deg)
    }
}

/// A box `[x0, y0, z0, x1, y1, z1]` in metres with every max above its min.
pub(crate) fn check_box(field: &str, r: &[f64; 6]) -> Result<()> {
    for (i, v) in r.iter().enumerate() {
        METRES.check(&format!("{field}[{i}]"), *v)?;
    }
    for a in 0..3 {
        if !(r[a + 3] > r[a]) {
            return Err(Error::Config(format!("`{field}`: max {} is not above min {} on axis {a}", r[a + 3], r[a])));
        }
    }
    Ok(())
}

/// The image size a camera's calibration is for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSize {
    pub width: usize,
    pub height: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CamerasConfig {
    pub r#static: CameraSize,
    pub gripper: CameraSize,
}

impl CamerasConfig {
    pub fn validate(&self) -> Result<()> {
        for (name, c) in [("static", &self.r#static), ("gripper", &self.gripper)] {
            CAMERA_SIZE.check(&format!("cameras.{name}.width"), c.width)?;
            CAMERA_SIZE.check(&format!("cameras.{name}.height"), c.height)?;
        }
        Ok(())
    }

    /// The size of camera `role` (`static` or `gripper`).
    pub fn size(&self, role: &str) -> &CameraSize {
        if role == "static" {
            &self.r#static
        } else {
            &self.gripper
        }
    }
}

impl Default for CamerasConfig {
    fn default() -> Self {
        Self { r#static: CameraSize { width: 200, height: 200 }, gripper: CameraSize { width: 84, height: 84 } }
    }
}

/// The whole model as the file describes it. Sections after `vision` are optional so a file can
/// hold only the stages it has (the ViT fixture has no UVFormer); [`ModelConfig::paper`] has
/// them all. Stages take the checked views [`MediaConfig`], [`LanguageConfig`] and
/// [`FullConfig`], built once, which name every missing section.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub vision: VisionConfig,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub uvformer: Option<UvFormerConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub petr: Option<PetrConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub perceiver: Option<PerceiverConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cameras: Option<CamerasConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub decoder: Option<DecoderConfig>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub policy: Option<PolicyConfig>,
}

const MEDIA_SECTIONS: [&str; 3] = ["uvformer", "petr", "perceiver"];
const LANGUAGE_SECTIONS: [&str; 2] = ["decoder", "policy"];

impl ModelConfig {
    pub fn paper() -> Self {
        Self {
            vision: VisionConfig::default(),
            uvformer: Some(UvFormerConfig::default()),
            petr: Some(PetrConfig::default()),
            perceiver: Some(PerceiverConfig::default()),
            cameras: Some(CamerasConfig::default()),
            decoder: Some(DecoderConfig::default()),
            policy: Some(PolicyConfig::default()),
        }
    }

    /// True when the file describes the decoder and the policy head.
    pub fn has_policy(&self) -> bool {
        self.decoder.is_some() && self.policy.is_some()
    }

    /// True when the file describes the UVFormer and gripper branch (media output).
    pub fn has_media(&self) -> bool {
        self.uvformer.is_some() && self.petr.is_some() && self.perceiver.is_some()
    }

    /// The configuration of the committed test fixtures.
    pub fn tiny() -> Self {
        Self {
            vision: VisionConfig { image_size: 56, patch_size: 14, width: 64, layers: 2, heads: 4, mlp_dim: 256, ..Default::default() },
            uvformer: Some(UvFormerConfig { heads: 4, ..Default::default() }),
            petr: Some(PetrConfig { hidden: 256, ..Default::default() }),
            perceiver: Some(PerceiverConfig { layers: 2, heads: 2, dim_head: 32, latents: 64, ff_mult: 4 }),
            cameras: Some(CamerasConfig::default()),
            decoder: Some(DecoderConfig {
                d_model: 64,
                heads: 4,
                layers: 3,
                vocab: 483,
                cross_heads: 2,
                cross_dim_head: 16,
                ..Default::default()
            }),
            policy: Some(PolicyConfig { lstm_hidden: 32, lstm_layers: 4, window: 12, mlp: vec![32, 16, 8] }),
        }
    }

    /// The configuration in a weight or fixture file's metadata (`robouniview.config`).
    pub fn from_file(f: &SafetensorsFile) -> Result<Self> {
        let md = f.metadata();
        let json = md.get("robouniview.config").ok_or_else(|| Error::Format {
            path: f.path().into(),
            message: "metadata has no `robouniview.config` (see docs/weights.md)".into(),
        })?;
        Self::from_json(json).map_err(|e| Error::Format { path: f.path().into(), message: e.to_string() })
    }

    /// The vision half's sections, or an error naming the missing ones.
    pub fn media(&self) -> Result<MediaConfig> {
        match (&self.uvformer, &self.petr, &self.perceiver) {
            (Some(u), Some(p), Some(r)) => {
                Ok(MediaConfig { vision: self.vision.clone(), uvformer: u.clone(), petr: p.clone(), perceiver: r.clone() })
            }
            _ => Err(self.missing("the vision half", &MEDIA_SECTIONS)),
        }
    }

    /// The language half's sections, or an error naming the missing ones.
    pub fn language(&self) -> Result<LanguageConfig> {
        match (&self.decoder, &self.policy) {
            (Some(d), Some(p)) => Ok(LanguageConfig { media_width: self.vision.width, decoder: d.clone(), policy: p.clone() }),
            _ => Err(self.missing("the language half", &LANGUAGE_SECTIONS)),
        }
    }

    /// Every section a policy needs, or one error naming all that are missing.
    pub fn full(&self) -> Result<FullConfig> {
        match (self.media(), self.language()) {
            (Ok(media), Ok(language)) => Ok(FullConfig { media, language }),
            _ => Err(self.missing("a policy", &[&MEDIA_SECTIONS[..], &LANGUAGE_SECTIONS[..]].concat())),
        }
    }

    /// An error naming the sections of `needed` the configuration lacks.
    fn missing(&self, what: &str, needed: &[&str]) -> Error {
        let present = |n: &str| match n {
            "uvformer" => self.uvformer.is_some(),
            "petr" => self.petr.is_some(),
            "perceiver" => self.perceiver.is_some(),
            "decoder" => self.decoder.is_some(),
            _ => self.policy.is_some(),
        };
        let absent: Vec<String> = needed.iter().filter(|n| !present(n)).map(|n| format!("`{n}`")).collect();
        Error::Config(format!("{what} needs the section(s) {}, which the configuration lacks (see docs/weights.md)", absent.join(", ")))
    }

    /// Parse and [`validate`](Self::validate). `{}` (no section at all) is the paper
    /// configuration, every section with its defaults; a configuration that names sections holds
    /// only those stages (the ViT fixture names only `vision`).
    pub fn from_json(s: &str) -> Result<Self> {
        let value: serde_json::Value = serde_json::from_str(s).map_err(|e| json_error(s, e))?;
        let c = match value.as_object() {
            Some(sections) if sections.is_empty() => Self::paper(),
            // Parsed from the text (not the value) so a type error has a line and column.
            _ => serde_json::from_str(s).map_err(|e| json_error(s, e))?,
        };
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|_| "{}".into())
    }

    /// Every present section within its bounds (docs/weights.md, "Bounds") and consistent with
    /// the others; nothing is allocated before this passes.
    pub fn validate(&self) -> Result<()> {
        self.vision.validate()?;
        if let Some(u) = &self.uvformer {
            u.validate(self.vision.width)?;
        }
        if let Some(p) = &self.petr {
            p.validate()?;
        }
        if let Some(p) = &self.perceiver {
            p.validate()?;
        }
        if let Some(c) = &self.cameras {
            c.validate()?;
        }
        if let Some(d) = &self.decoder {
            d.validate()?;
        }
        if let Some(p) = &self.policy {
            p.validate()?;
        }
        Ok(())
    }
}

/// serde's message with the text just before the error (serde does not name the field of a
/// nested value: `"window": -1` reads as "invalid value: integer `-1`, expected usize").
fn json_error(text: &str, e: serde_json::Error) -> Error {
    let line = text.lines().nth(e.line().saturating_sub(1)).unwrap_or("");
    let end = line.char_indices().map(|(i, _)| i).nth(e.column()).unwrap_or(line.len());
    let start = line[..end].char_indices().rev().map(|(i, _)| i).nth(47).unwrap_or(0);
    Error::Config(format!("invalid JSON: {e} (near `{}`)", &line[start..end]))
}

/// The vision half's configuration: every section present.
#[derive(Debug, Clone, PartialEq)]
pub struct MediaConfig {
    pub vision: VisionConfig,
    pub uvformer: UvFormerConfig,
    pub petr: PetrConfig,
    pub perceiver: PerceiverConfig,
}

impl MediaConfig {
    /// Rows of the media: the unified view's queries, then the perceiver's latents.
    pub fn media_rows(&self) -> usize {
        self.uvformer.queries() + self.perceiver.latents
    }
}

/// The language half's configuration: decoder and policy head, over media of `media_width`.
#[derive(Debug, Clone, PartialEq)]
pub struct LanguageConfig {
    /// The width of the media tokens (`vision.width`).
    pub media_width: usize,
    pub decoder: DecoderConfig,
    pub policy: PolicyConfig,
}

/// Everything a policy needs.
#[derive(Debug, Clone, PartialEq)]
pub struct FullConfig {
    pub media: MediaConfig,
    pub language: LanguageConfig,
}
