//! Broken weight files give clear errors or warnings, never a panic: a truncated file, a
//! corrupted header, a wrong dtype, an extra tensor (warning), missing tensors (one error
//! listing all), a NaN weight, a configuration that contradicts the tensor shapes.
use std::collections::HashMap;
use std::path::PathBuf;

use robouniview::policy::{Policy, PolicyOptions};
use safetensors::tensor::TensorView;
use safetensors::Dtype;

const WEIGHTS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/policy_tiny.safetensors");

struct Owned {
    name: String,
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn read() -> (Vec<Owned>, HashMap<String, String>) {
    let bytes = std::fs::read(WEIGHTS).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut v: Vec<Owned> = st
        .tensors()
        .into_iter()
        .map(|(name, t)| Owned { name, dtype: t.dtype(), shape: t.shape().to_vec(), data: t.data().to_vec() })
        .collect();
    v.sort_by(|a, b| a.name.cmp(&b.name));
    (v, meta.metadata().clone().unwrap_or_default())
}

fn write(name: &str, tensors: &[Owned], meta: HashMap<String, String>) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("ruv-robust-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|t| (t.name.clone(), TensorView::new(t.dtype, t.shape.clone(), &t.data).unwrap())).collect();
    safetensors::serialize_to_file(views, Some(meta), &path).unwrap();
    path
}

fn load(path: &std::path::Path) -> Result<Policy, String> {
    Policy::load(path.to_str().unwrap(), None, &PolicyOptions::default()).map_err(|e| e.to_string())
}

/// The error a load must give.
fn load_err(path: &std::path::Path) -> String {
    match load(path) {
        Ok(_) => panic!("{} loaded but should not", path.display()),
        Err(e) => e,
    }
}

#[test]
fn truncated_file_and_corrupted_header() {
    let bytes = std::fs::read(WEIGHTS).unwrap();
    let dir = std::env::temp_dir().join(format!("ruv-robust-raw-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let truncated = dir.join("truncated.safetensors");
    std::fs::write(&truncated, &bytes[..bytes.len() / 2]).unwrap();
    let e = load_err(&truncated);
    assert!(e.contains("truncated.safetensors") && e.contains("not a valid safetensors file"), "{e}");

    let mut bad = bytes.clone();
    for b in &mut bad[8..40] {
        *b = b'#';
    }
    let corrupted = dir.join("corrupted.safetensors");
    std::fs::write(&corrupted, &bad).unwrap();
    let e = load_err(&corrupted);
    assert!(e.contains("corrupted.safetensors") && e.contains("not a valid safetensors file"), "{e}");

    let e = load_err(&dir.join("absent.safetensors"));
    assert!(e.contains("absent.safetensors"), "{e}");
    let tiny = dir.join("tiny.safetensors");
    std::fs::write(&tiny, b"abc").unwrap();
    assert!(load(&tiny).is_err());
}

#[test]
fn wrong_dtype_and_nan_weight_are_named() {
    let (mut t, meta) = read();
    let target = "perceiver.latents";
    let nan_target = "lm_head.embed_state.weight";
    for x in t.iter_mut() {
        if x.name == target {
            x.dtype = Dtype::I32;
        }
        if x.name == nan_target {
            x.data[0..4].copy_from_slice(&f32::NAN.to_le_bytes());
        }
    }
    let e = load_err(&write("dtype.safetensors", &t, meta));
    assert!(e.contains(target) && e.contains("I32"), "{e}");
    assert!(e.contains(nan_target) && e.contains("NaN"), "{e}");
    assert!(e.contains("2 problems"), "both problems reported at once: {e}");
}

#[test]
fn missing_tensors_are_listed_in_one_error() {
    let (t, meta) = read();
    let drop = ["uvformer.query_embed.weight", "lm_head.rnn.weight_hh_l2", "vision_encoder.visual.ln_pre.bias"];
    let kept: Vec<Owned> = t.into_iter().filter(|x| !drop.contains(&x.name.as_str())).collect();
    let e = load_err(&write("missing.safetensors", &kept, meta));
    for d in drop {
        assert!(e.contains(d), "{d} not named in: {e}");
    }
    assert!(e.contains("3 problems"), "{e}");
}

#[test]
fn extra_tensor_is_a_warning() {
    let (mut t, meta) = read();
    t.push(Owned { name: "something.unexpected".into(), dtype: Dtype::F32, shape: vec![2], data: vec![0; 8] });
    let p = match load(&write("extra.safetensors", &t, meta)) {
        Ok(p) => p,
        Err(e) => panic!("an extra tensor only warns: {e}"),
    };
    // Only that one: the tensors of the checkpoint's unused modules and of the decoder layer
    // `before_last` does not run are expected to go unread.
    assert_eq!(p.load_warnings().len(), 1, "{:?}", p.load_warnings());
    assert!(p.load_warnings()[0].contains("something.unexpected"), "{:?}", p.load_warnings());
}

#[test]
fn configuration_that_contradicts_the_tensors() {
    let (t, mut meta) = read();
    let cfg = meta.get("robouniview.config").unwrap().replace("\"lstm_hidden\": 32", "\"lstm_hidden\": 48");
    assert!(cfg.contains("\"lstm_hidden\": 48"), "fixture config format changed: {cfg}");
    meta.insert("robouniview.config".into(), cfg);
    let e = load_err(&write("contradict.safetensors", &t, meta.clone()));
    assert!(e.contains("lm_head.rnn.weight_hh_l0") && e.contains("[192, 48]") && e.contains("[128, 32]"), "{e}");

    meta.insert("robouniview.config".into(), "{\"vision\": {\"width\": 63}}".into());
    let e = load_err(&write("badcfg.safetensors", &t, meta.clone()));
    assert!(e.contains("configuration") || e.contains("vision"), "{e}");
    meta.insert("robouniview.config".into(), "not json".into());
    let e = load_err(&write("notjson.safetensors", &t, meta));
    assert!(e.contains("invalid JSON"), "{e}");
}

#[test]
fn misspelt_tensor_is_named_both_ways() {
    let (mut t, meta) = read();
    let right = "vision_encoder.visual.transformer.resblocks.0.attn.in_proj_weight";
    let wrong = "vision_encoder.visual.transformer.resblocks.0.attn.in_proj.weight";
    let x = t.iter_mut().find(|x| x.name == right).unwrap();
    x.name = wrong.into();
    let e = load_err(&write("misspelt.safetensors", &t, meta));
    assert!(e.contains(&format!("missing tensor `{right}`")), "{e}");
    assert!(e.contains(&format!("`{wrong}`, which no stage reads")), "{e}");
}

#[test]
fn swapped_tensor_names_are_reported() {
    // Two tensors of different shapes under each other's names: both named, with both shapes.
    // (Two tensors of the same shape swapped cannot be told apart by a file's names and shapes.)
    let (mut t, meta) = read();
    let (a, b) = ("lm_head.rnn.weight_ih_l0", "lm_head.rnn.weight_hh_l0");
    for x in t.iter_mut() {
        if x.name == a {
            x.name = b.into();
        } else if x.name == b {
            x.name = a.into();
        }
    }
    let e = load_err(&write("swapped.safetensors", &t, meta));
    assert!(e.contains(&format!("tensor `{a}` has shape [128, 32], expected [128, 64]")), "{e}");
    assert!(e.contains(&format!("tensor `{b}` has shape [128, 64], expected [128, 32]")), "{e}");
    assert!(e.contains("2 problems"), "{e}");
}
