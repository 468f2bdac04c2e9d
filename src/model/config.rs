//! Model configuration: travels as JSON in the weight file's metadata (`docs/weights.md`).
//! Every field defaults to the paper model, so `{}` is the paper configuration.

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::ops::Activation;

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
            std: [0.26862954, 0.26130258, 0.27577711],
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
    pub fn activation(&self) -> Result<Activation> {
        match self.act.as_str() {
            "quick_gelu" => Ok(Activation::QuickGelu),
            "gelu" => Ok(Activation::Gelu),
            other => Err(Error::Config(format!("vision.act `{other}` (use quick_gelu or gelu)"))),
        }
    }
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Config(format!("vision: {m}")));
        if self.patch_size == 0 || self.image_size == 0 || self.image_size % self.patch_size != 0 {
            return bad(format!("image_size {} is not a positive multiple of patch_size {}", self.image_size, self.patch_size));
        }
        if self.heads == 0 || self.width % self.heads != 0 {
            return bad(format!("width {} is not divisible by heads {}", self.width, self.heads));
        }
        if self.head_dim() % 4 != 0 || self.head_dim() > 128 {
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

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    pub vision: VisionConfig,
}

impl ModelConfig {
    pub fn paper() -> Self {
        Self::default()
    }

    /// The configuration of the committed test fixtures.
    pub fn tiny() -> Self {
        Self {
            vision: VisionConfig { image_size: 56, patch_size: 14, width: 64, layers: 2, heads: 4, mlp_dim: 256, ..Default::default() },
        }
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
        self.vision.validate()
    }
}
