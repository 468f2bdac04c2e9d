//! The list of expected tensors is derived from the stages' load code (a dry run), so it must be
//! exactly what a real weight file provides: every tensor the load reads present in
//! `policy_tiny.safetensors`, and every tensor of the file the load does not read one of the
//! known-unused kinds (the checkpoint's unused modules, and the decoder layer `before_last`
//! never runs). The decoder variant changes the list as the load code does.
use std::collections::BTreeSet;

use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::decoder::HiddenLayers;
use robouniview::internals::model::{known_unused, tensor_specs};
use robouniview::internals::weights::{SafetensorsFile, WeightSource};

const WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policy_tiny.safetensors");

fn sets(cfg: &ModelConfig, f: &SafetensorsFile) -> (BTreeSet<String>, BTreeSet<String>) {
    let specs = tensor_specs(cfg).unwrap();
    let expected: BTreeSet<String> = specs.iter().map(|s| s.name.clone()).collect();
    assert_eq!(expected.len(), specs.len(), "a tensor is read twice");
    // Present with the shapes and dtypes the load code asks for, and finite.
    f.validate(&specs).unwrap();
    (expected, f.names().into_iter().collect())
}

#[test]
fn expected_tensors_are_the_files_used_tensors() {
    let f = SafetensorsFile::open(WEIGHTS).unwrap();
    let cfg = ModelConfig::from_file(&f).unwrap();
    let (expected, file) = sets(&cfg, &f);
    assert_eq!(expected.len(), 177);
    let missing: Vec<_> = expected.difference(&file).collect();
    assert!(missing.is_empty(), "{missing:?}");
    let unused: BTreeSet<&String> = file.difference(&expected).collect();
    let known: BTreeSet<&String> = unused.iter().copied().filter(|n| known_unused(n)).collect();
    // The checkpoint's unused modules: ln_post, proj, level embeddings, the UVFormer layers'
    // norm1/norm3/linear1/linear2 (8 per layer, 2 layers), ln_f.
    assert_eq!(known.len(), 3 + 2 + 16 + 1, "{known:?}");
    // The rest is the last decoder layer, which `before_last` does not run (3 layers, 2 run).
    let last: Vec<&&String> = unused.difference(&known).collect();
    assert_eq!(last.len(), 11 + 8, "{last:?}");
    let decoder = cfg.decoder.as_ref().unwrap();
    for n in last {
        assert!(n.starts_with("lang_encoder.gated_cross_attn_layers.2.") || n.starts_with("lang_encoder.transformer.blocks.2."), "{n}");
        assert!(decoder.skips(n), "{n}");
    }
    assert!(!decoder.skips("lang_encoder.transformer.blocks.1.ln_1.weight"));
}

#[test]
fn final_norm_reads_the_last_layer_and_ln_f() {
    let f = SafetensorsFile::open(WEIGHTS).unwrap();
    let mut cfg = ModelConfig::from_file(&f).unwrap();
    if let Some(d) = cfg.decoder.as_mut() {
        d.hidden_layers = HiddenLayers::FinalNorm;
    }
    let (expected, file) = sets(&cfg, &f);
    assert_eq!(expected.len(), 177 + 11 + 8 + 1);
    assert!(expected.contains("lang_encoder.transformer.ln_f.weight"));
    let unused: Vec<_> = file.difference(&expected).collect();
    assert!(unused.iter().all(|n| known_unused(n)), "{unused:?}");
    assert_eq!(unused.len(), 3 + 2 + 16);
}

#[test]
fn partial_configurations_list_their_stages() {
    let mut cfg = ModelConfig::tiny();
    let full = tensor_specs(&cfg).unwrap().len();
    cfg.decoder = None;
    let media = tensor_specs(&cfg).unwrap();
    assert!(media.iter().all(|s| !s.name.starts_with("lang_encoder.") && !s.name.starts_with("lm_head.")));
    cfg.uvformer = None;
    let vit = tensor_specs(&cfg).unwrap();
    assert!(vit.iter().all(|s| s.name.starts_with("vision_encoder.visual.")));
    assert!(vit.len() < media.len() && media.len() < full);
    // 4 tensors and 12 per block.
    assert_eq!(vit.len(), 4 + 1 + 12 * cfg.vision.layers);
}
