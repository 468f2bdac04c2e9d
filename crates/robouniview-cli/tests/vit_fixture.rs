//! The tiny CLIP ViT fixture (written by `reference/make_fixtures.py` with open_clip in fp32),
//! stage by stage: resized image byte-exact, every float stage at relative error <= 1e-4
//! (see `robouniview_cli::verify` for why that bound).
mod common;

use robouniview_cli::verify::{verify_file, FLOAT_REL_TOL};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures/vit_tiny.safetensors");

#[test]
fn vit_tiny_matches_pytorch_stage_by_stage() {
    let ctx = common::context();
    let reports = verify_file(&ctx, FIXTURE).expect("fixture runs");
    let stages: Vec<&str> = reports.iter().map(|r| r.stage.as_str()).collect();
    for want in ["resized", "normalized", "patch_embed", "ln_pre", "block.0", "block.1", "vit_tokens"] {
        assert!(stages.contains(&want), "stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
        if r.mismatches.is_none() {
            assert!(r.rel <= FLOAT_REL_TOL);
        }
    }
}

#[test]
fn corrupted_weight_is_reported_by_name() {
    // Break one tensor's shape in a copy of the fixture: the error must name it.
    use safetensors::tensor::TensorView;
    let bytes = std::fs::read(FIXTURE).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let target = "vision_encoder.visual.transformer.resblocks.1.mlp.c_fc.bias";
    let mut owned: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in st.tensors() {
        if name == "vision_encoder.visual.ln_pre.weight" {
            continue; // and drop one tensor entirely
        }
        let (shape, data) = if name == target {
            (vec![t.shape()[0] - 4], t.data()[..t.data().len() - 16].to_vec())
        } else {
            (t.shape().to_vec(), t.data().to_vec())
        };
        owned.push((name, t.dtype(), shape, data));
    }
    let views: Vec<(String, TensorView)> =
        owned.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    let dir = std::env::temp_dir().join(format!("ruv-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("broken.safetensors");
    safetensors::serialize_to_file(views, meta.metadata().clone(), &path).unwrap();
    let ctx = common::context();
    let err = verify_file(&ctx, path.to_str().unwrap()).expect_err("broken fixture must fail").to_string();
    assert!(err.contains(target) && err.contains("[252]") && err.contains("[256]"), "{err}");
    assert!(err.contains("vision_encoder.visual.ln_pre.weight"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}
