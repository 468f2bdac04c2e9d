//! The first end-to-end check: a recorded 20-step episode (moving gripper camera, two subtasks,
//! a truncated instruction) replayed through `Policy` loaded from the tiny weight file, against
//! the PyTorch reference (`reference/make_policy_fixture.py`): token ids, the reference points'
//! validity and gripper decisions identical at every step, actions and intermediate features at relative error <= 1e-4.
use robouniview::internals::ops::WeightStorage;
use robouniview::policy::PolicyOptions;
use robouniview_cli::verify::StageReport;
use robouniview_cli::verify_episode::verify_policy_episode;

#[test]
fn episode_matches_pytorch_end_to_end() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures");
    let reports = verify_policy_episode(
        &format!("{dir}/policy_tiny.safetensors"),
        None,
        &format!("{dir}/episode_tiny.safetensors"),
        &PolicyOptions::default(),
    )
    .expect("episode replays");
    let stages: Vec<String> = reports.iter().map(|r| r.stage.split(' ').next().unwrap_or("").to_string()).collect();
    for want in ["valid", "media", "token_ids", "pooled", "feature", "lstm_out", "action.arm", "action.gripper", "gripper_prob"] {
        assert!(stages.iter().any(|s| s == want), "stage {want} not checked; checked {stages:?}");
    }
    for r in &reports {
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
    }
}

#[test]
fn tokenizer_file_and_embedded_tokenizer_agree() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures");
    let tok = concat!(env!("CARGO_MANIFEST_DIR"), "/../../weights/tokenizer_tiny.json");
    let reports = verify_policy_episode(
        &format!("{dir}/policy_tiny.safetensors"),
        Some(tok),
        &format!("{dir}/episode_tiny.safetensors"),
        &PolicyOptions::default(),
    )
    .unwrap();
    assert!(reports.iter().all(|r| r.pass));
}

/// The converter's f16 output (reference/convert_checkpoint.py on synthetic checkpoints in the
/// authors' layout, reference/make_checkpoint_fixtures.py): token ids and every gripper decision
/// identical; floats within 5e-2 relative. (Its f32 output is tensor-for-tensor identical to
/// policy_tiny.safetensors, which the script asserts; it is not committed, to keep the fixtures
/// under 20 MB.)
/// Half precision keeps 11 significant bits (rounding 2^-11 = 4.9e-4 per weight); through the
/// 4-layer LSTM and its 12-step re-run that grows to the 2e-2 measured on `lstm_out`, so 5e-2
/// passes f16 rounding and still fails a wrong tensor (errors of order 1).
pub const F16_REL_TOL: f64 = robouniview_cli::verify::F16_REL_TOL;

#[test]
fn f16_weights_verify_within_their_tolerance() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures");
    let reports = verify_policy_episode(
        &format!("{dir}/converted/policy_tiny_converted_f16.safetensors"),
        None,
        &format!("{dir}/episode_tiny.safetensors"),
        &PolicyOptions::default(),
    )
    .unwrap();
    for r in reports {
        let r = r.with_tolerance(F16_REL_TOL);
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
    }
}

/// The f32 weight file with its matmul weights stored as f16 on the GPU (`--weights-f16`),
/// against the episode recorded with the f32 weights: the same contract as an f16 weight file
/// (token ids and every gripper decision identical, floats within [`F16_REL_TOL`]). Only the
/// Linear weights are rounded here (biases, norms, embeddings stay f32).
#[test]
fn f16_weight_storage_verifies_within_its_tolerance() {
    let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/fixtures");
    let options = PolicyOptions { weight_storage: WeightStorage::F16, ..Default::default() };
    let reports =
        verify_policy_episode(&format!("{dir}/policy_tiny.safetensors"), None, &format!("{dir}/episode_tiny.safetensors"), &options)
            .unwrap();
    let stage = |name: &str| -> &StageReport {
        reports.iter().find(|r| r.stage.split(' ').next() == Some(name)).unwrap_or_else(|| panic!("stage {name} not checked"))
    };
    for exact in ["token_ids", "action.gripper"] {
        assert_eq!(stage(exact).mismatches, Some(0), "{}", stage(exact).line());
    }
    for r in &reports {
        let r = r.clone().with_tolerance(F16_REL_TOL);
        println!("{}", r.line());
        assert!(r.pass, "{}", r.line());
    }
    // The weights really were rounded: with f32 storage lstm_out is at 9e-6.
    assert!(stage("lstm_out").rel > 1e-4, "{}", stage("lstm_out").line());
}
