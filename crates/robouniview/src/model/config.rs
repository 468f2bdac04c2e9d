//! Model configuration: travels as JSON in the weight file's metadata (`docs/weights.md`).
//! Every field defaults to the paper model, so `{}` is the paper configuration.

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
        let bad = |m: String| Err(Error::Config(format!("vision: {m}")));
        if self.patch_size == 0 || self.image_size == 0 || !self.image_size.is_multiple_of(self.patch_size) {
            return bad(format!("image_size {} is not a positive multiple of patch_size {}", self.image_size, self.patch_size));
        }
        if self.heads == 0 || !self.width.is_multiple_of(self.heads) {
            return bad(format!("width {} is not divisible by heads {}", self.width, self.heads));
        }
        if !self.head_dim().is_multiple_of(4) || self.head_dim() > 128 {
            return bad(format!("head dim {} must be a multiple of 4 and at most 128", self.head_dim()));
        }
        if self.layers == 0 || self.mlp_dim == 0 {
            return bad("layers and mlp_dim must be positive".into());
        }
        if !(self.ln_eps > 0.0) || self.std.iter().any(|s| !(*s > 0.0)) {
            return bad("ln_eps and std must be positive".into());
        }
        self.activation().map(|_| ())
    }
}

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

    pub fn from_json(s: &str) -> Result<Self> {
        let c: Self = serde_json::from_str(s).map_err(|e| Error::Config(format!("invalid JSON: {e}")))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).unwrap_or_else(|_| "{}".into())
    }

    pub fn validate(&self) -> Result<()> {
        self.vision.validate()?;
        if let Some(u) = &self.uvformer {
            u.validate(self.vision.width)?;
        }
        if let Some(p) = &self.perceiver {
            p.validate()?;
        }
        if let Some(d) = &self.decoder {
            d.validate()?;
        }
        if let Some(p) = &self.policy {
            p.validate()?;
        }
        if let Some(p) = &self.petr {
            if p.depths.is_empty()
                || p.hidden == 0
                || p.image_size == 0
                || !(p.fov_deg > 0.0 && p.fov_deg < 180.0)
                || (0..3).any(|i| !(p.range[i + 3] > p.range[i]))
            {
                return Err(Error::Config(format!("petr: {p:?} (needs depths, hidden > 0, range max > min)")));
            }
        }
        Ok(())
    }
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
