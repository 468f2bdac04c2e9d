//! The model, one stage per file; the two halves of a step (`media.rs`: vision, `language.rs`:
//! decoder and policy head); weights by name (`loader.rs`); what verification reads back
//! (`probe.rs`).
pub mod config;
pub mod decoder;
pub mod language;
pub(crate) mod loader;
pub mod media;
pub mod occupancy;
pub mod perceiver;
pub mod petr;
pub mod policy_head;
pub mod probe;
pub mod reference_points;
pub mod uvformer;
pub mod vit;

use crate::error::Result;
pub use crate::ops::WeightStorage;
use crate::weights::{TensorSpec, WeightSource};
use config::{FullConfig, ModelConfig};
use loader::{HasWeights, Kind, Scope};
use std::collections::HashSet;

/// Both halves of a policy.
pub(crate) struct PolicyWeights<K: Kind> {
    pub media: media::Weights<K>,
    pub language: language::Weights<K>,
}

impl HasWeights for FullConfig {
    type Weights<K: Kind> = PolicyWeights<K>;
    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<PolicyWeights<K>> {
        Ok(PolicyWeights { media: self.media.weights(vb)?, language: self.language.weights(vb)? })
    }
}

/// Every tensor the configuration's stages read, from their load code (a dry run): the whole
/// policy when every section is there, else the vision half (or the ViT alone) and the language
/// half where configured.
pub fn tensor_specs(cfg: &ModelConfig) -> Result<Vec<TensorSpec>> {
    if let Ok(full) = cfg.full() {
        return loader::expected(&full);
    }
    let mut specs = match cfg.media() {
        Ok(m) => loader::expected(&m)?,
        Err(_) => loader::expected(&cfg.vision)?,
    };
    if let Ok(l) = cfg.language() {
        specs.extend(loader::expected(&l)?);
    }
    Ok(specs)
}

/// Every tensor a stage's configuration reads (a dry run of its load code): a [`FullConfig`],
/// [`config::MediaConfig`], [`config::LanguageConfig`] or [`config::VisionConfig`].
#[allow(private_bounds)] // HasWeights is the loader's; the configurations implement it.
pub fn expected_tensors<W: HasWeights>(cfg: &W) -> Result<Vec<TensorSpec>> {
    loader::expected(cfg)
}

/// Tensor names `src` holds that none of `specs` asks for and that are not known to go unread
/// (the checkpoint's unused modules, the decoder layers `decoder` does not run, fixture inputs
/// and expected outputs).
pub fn unused_tensors(src: &dyn WeightSource, specs: &[TensorSpec], decoder: Option<&decoder::DecoderConfig>) -> Vec<String> {
    unused(src, specs, |n| decoder.is_some_and(|d| d.skips(n)))
}

/// Tensor names the source holds that no spec asks for, are not known to be unused and that
/// `skipped` does not expect to go unread (warnings: a misspelt name shows up here and as a
/// missing tensor). Fixture inputs and expected outputs are not weights.
pub(crate) fn unused(src: &dyn WeightSource, specs: &[TensorSpec], skipped: impl Fn(&str) -> bool) -> Vec<String> {
    let wanted: HashSet<&str> = specs.iter().map(|s| s.name.as_str()).collect();
    src.names()
        .into_iter()
        .filter(|n| {
            !wanted.contains(n.as_str())
                && !known_unused(n)
                && !skipped(n)
                && !n.starts_with("input.")
                && !n.starts_with("expected.")
                && !n.starts_with("resize.")
        })
        .collect()
}

/// Tensors a checkpoint carries that inference never reads (docs/model.md §2, §4, §10): not warned about.
pub fn known_unused(name: &str) -> bool {
    const UNUSED_SUFFIXES: &[&str] = &[
        ".norm1.weight",
        ".norm1.bias",
        ".norm3.weight",
        ".norm3.bias",
        ".linear1.weight",
        ".linear1.bias",
        ".linear2.weight",
        ".linear2.bias",
    ];
    name.starts_with("vision_encoder.visual.ln_post.")
        || name == "vision_encoder.visual.proj"
        || (name.starts_with("vision_encoder.") && !name.starts_with("vision_encoder.visual."))
        || name.starts_with("uvformer.cam_level_embed")
        || name.starts_with("uvformer.feat_level_embed")
        || name.starts_with("uvformer.level_embed")
        || (name.starts_with("uvformer.") && UNUSED_SUFFIXES.iter().any(|s| name.ends_with(s)))
        || name.starts_with("lang_encoder.transformer.ln_f.")
        || name.starts_with("lang_encoder.transformer.norm_f.")
}
