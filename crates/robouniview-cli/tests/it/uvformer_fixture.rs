//! UVFormer and gripper branch against the PyTorch reference (`reference/make_fixtures.py`):
//! reference points, validity, points behind a camera and valid_weight exactly; the cameras'
//! f64 projections at relative error <= 1e-12; every float stage (both halves of each UVFormer
//! layer included) at relative error <= 1e-4. Two calibrations with the same weights: the training cameras and an unseen pair.
use crate::common;

use robouniview_cli::verify::verify_file;

fn check(name: &str) {
    let path = format!("{}/../../tests/fixtures/{name}", env!("CARGO_MANIFEST_DIR"));
    let ctx = common::context();
    let reports = verify_file(&ctx, &path).expect("fixture runs");
    let stages: Vec<&str> = reports.iter().map(|r| r.stage.as_str()).collect();
    for want in [
        "calib.static",
        "calib.gripper",
        "roundtrip.static",
        "roundtrip.gripper",
        "cam.static.depth",
        "cam.static.uv",
        "cam.static.uv_roundtrip",
        "cam.gripper.depth",
        "cam.gripper.uv",
        "cam.gripper.uv_roundtrip",
        "ref_points",
        "ref_valid",
        "behind",
        "valid_weight",
        "uvformer.layer.0.self",
        "uvformer.layer.0",
        "uvformer.layer.1.self",
        "uvformer.layer.1",
        "uvformer.out",
        "sine_pos",
        "uv_tokens",
        "petr_coords",
        "petr_pe",
        "gripper_tokens",
        "perceiver",
        "media",
    ] {
        assert!(stages.contains(&want), "{name}: stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{name}: {}", r.line());
        assert!(r.pass, "{name}: {}", r.line());
    }
}

#[test]
fn uvformer_and_gripper_branch_match_pytorch() {
    check("uvformer_tiny.safetensors");
}

#[test]
fn unseen_camera_matches_pytorch() {
    check("uvformer_tiny_unseen.safetensors");
}
