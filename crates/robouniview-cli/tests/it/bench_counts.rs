//! `bench --json` reports what each step's submission records: compute dispatches, compute
//! passes and buffer copies per stage and in all (`stages.step`), counted from the recorded
//! plans. Checked against counts derived from the tiny model's configuration, and between the
//! batch sizes of `bench --batch`.
//!
//! The counts and their JSON come from the library (`robouniview_cli::bench`, which the command
//! calls with its flags' values and whose `to_json` it prints): checked in-process on the
//! binary's shared device, where a load compiles nothing another test compiled. One check runs
//! the command itself, for what it prints with `--json`.
use crate::common;

use std::process::{Command, Stdio};

use common::repo_path;
use robouniview::internals::gpu::{GpuOptions, KernelTier};
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::model::decoder::HiddenLayers;
use robouniview_cli::bench::{bench_language, bench_policy, ModelChoice};
use robouniview_cli::bench_batch::bench_batches;
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_robouniview");

fn parse(json: &str) -> Value {
    serde_json::from_str(json).unwrap_or_else(|e| panic!("{e}: {json}"))
}

/// The GPU stages of a whole policy step, in order.
const GPU_STAGES: [&str; 6] = ["vit", "uvformer", "gripper", "decoder", "head", "lstm"];

fn bench_json(args: &[&str]) -> Value {
    let o = Command::new(BIN).args(args).current_dir(repo_path("")).stderr(Stdio::piped()).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| panic!("{args:?}: {e}: {}", String::from_utf8_lossy(&o.stdout)))
}

fn count(v: &Value, stage: &str, field: &str) -> u64 {
    v[stage][field].as_u64().unwrap_or_else(|| panic!("no `{field}` count for stage `{stage}` in {v}"))
}

#[test]
fn a_step_reports_the_dispatches_its_plans_record() {
    // The gpu tier runs every ViT matmul of the tiny model as one dispatch (34 rows: one tile;
    // the 32-row patch embedding: one row-vector block).
    // `bench --model tiny --steps 1 --warmup 0 --json --kernels gpu`.
    let gpu = GpuOptions { kernel_tier: Some(KernelTier::Gpu), ..Default::default() };
    let j = parse(&bench_policy(&gpu, &ModelChoice::Tiny, 1, 0, 0, Default::default()).expect("bench runs").to_json());
    let stages = &j["stages"];
    // docs/model.md §2: per block ln_1, qkv, attention, out_proj, ln_2, c_fc, c_proj; before the
    // blocks patchify, conv1, class token + positions, ln_pre.
    let layers = ModelConfig::tiny().vision.layers as u64;
    assert_eq!(count(stages, "vit", "dispatches"), 4 + 7 * layers, "{stages}");
    // docs/model.md §6: per layer the gated cross-attention (norm, to_q, to_kv, attention, to_out,
    // ff norm, two FF Linears) and the MPT block (ln_1, Wqkv, the q and k LayerNorms as one
    // grouped dispatch, attention, out_proj, ln_2, two MLP Linears); then ln_f (llm-foundry
    // MPT only) and the guard's finiteness check.
    let dec = ModelConfig::tiny().decoder.expect("the tiny model has a decoder");
    let final_norm = u64::from(dec.hidden_layers == HiddenLayers::FinalNorm);
    assert_eq!(count(stages, "decoder", "dispatches"), 16 * dec.used_layers() as u64 + final_norm + 1, "{stages}");
    // docs/model.md §7, a full history of `window` positions: the history shift and this step's
    // W_ih0 product; per LSTM layer its input product (layer 0: a copy), the first position's
    // cell, one dispatch per later position (the recurrent product with the cell fused, which the
    // row-vector kernel does on lavapipe: it has subgroups) and the guard's check; the output
    // copy; the two MLP heads (a Linear per width, a check after each hidden one).
    let pol = ModelConfig::tiny().policy.expect("the tiny model has a policy head");
    let (layers, window, heads) = (pol.lstm_layers as u64, pol.window as u64, 2 * (2 * (pol.mlp.len() as u64 + 1) - 1));
    assert_eq!(count(stages, "lstm", "dispatches"), 2 + layers * (3 + window - 1) + 1 + heads, "{stages}");
    let (mut dispatches, mut passes, mut copies) = (0, 0, 0);
    for s in GPU_STAGES {
        assert!(count(stages, s, "dispatches") > 0, "{s}: {stages}");
        assert_eq!(count(stages, s, "passes"), 1, "one compute pass per stage: {s}: {stages}");
        dispatches += count(stages, s, "dispatches");
        passes += count(stages, s, "passes");
        copies += count(stages, s, "copies");
    }
    assert_eq!(count(stages, "step", "dispatches"), dispatches, "{stages}");
    assert_eq!(count(stages, "step", "passes"), passes, "{stages}");
    // At least the action and the guard's flags are read back.
    assert!(count(stages, "step", "copies") >= copies + 2, "{stages}");
    // Host stages record nothing on the GPU and carry no counts.
    assert!(stages["preprocess"].get("dispatches").is_none(), "{stages}");
}

#[test]
fn a_batch_reports_its_submission_and_shares_the_vit() {
    // `bench --model tiny --batch 1,2 --steps 1 --warmup 0 --json`.
    let report = bench_batches(&GpuOptions::default(), &ModelChoice::Tiny, &[1, 2], 1, 0, 0, Default::default()).expect("bench runs");
    let j = parse(&report.to_json());
    let rows = j["batches"].as_array().unwrap_or_else(|| panic!("no batches in {j}"));
    assert_eq!(rows.len(), 2, "{j}");
    for r in rows {
        let sum: u64 = GPU_STAGES.iter().map(|s| count(&r["stages"], s, "dispatches")).sum();
        assert_eq!(r["dispatches"].as_u64(), Some(sum), "{r}");
        assert!(r["passes"].as_u64().is_some() && r["copies"].as_u64().is_some(), "{r}");
    }
    let (one, two) = (&rows[0]["stages"], &rows[1]["stages"]);
    // The ViT runs once over every robot's images; the UVFormer and the LSTM once per robot. A
    // stage is one compute pass plus one more per copy of a matmul's x into a texture (the CPU
    // tile kernels' `CpuTilesXTexture`), which splits its pass.
    assert_eq!(count(two, "vit", "dispatches"), count(one, "vit", "dispatches"), "{j}");
    assert_eq!(count(two, "vit", "passes"), count(one, "vit", "passes"), "{j}");
    for s in ["uvformer", "lstm"] {
        assert_eq!(count(two, s, "dispatches"), 2 * count(one, s, "dispatches"), "{s}: {j}");
        assert_eq!(count(two, s, "passes"), 2 * count(one, s, "passes"), "{s}: {j}");
    }
    for s in GPU_STAGES {
        // One robot: each stage recorded once, so at most one more pass than its copies (a
        // product's x copy is one or two copies and splits the pass once).
        assert!(count(one, s, "passes") >= 1 && count(one, s, "passes") <= 1 + count(one, s, "copies"), "{s}: {j}");
    }
}

#[test]
fn the_language_half_benches_alone_and_by_kernel() {
    // `bench --model tiny --stage language --steps 1 --warmup 0 --json`, then with `--profile`.
    let ctx = common::context();
    let language = |profile| bench_language(&ctx, &ModelChoice::Tiny, 1, 0, 0, profile, Default::default()).expect("bench runs");
    let j = parse(&language(false).to_json());
    let stages = &j["stages"];
    for s in ["decoder", "head", "lstm"] {
        assert!(stages[s]["median_ms"].as_f64().is_some_and(|ms| ms > 0.0), "{s}: {stages}");
        assert!(count(stages, s, "dispatches") > 0, "{s}: {stages}");
    }
    // The plan records the language stages only.
    assert!(stages.get("vit").is_none(), "{stages}");
    let p = parse(&language(true).to_json());
    let kernels = p["profile_gpu_median_ms"].as_object().unwrap_or_else(|| panic!("no profile in {p}"));
    for s in ["decoder/", "head/", "lstm/"] {
        assert!(kernels.keys().any(|k| k.starts_with(s) && k.contains("matmul")), "no {s} matmul in {kernels:?}");
    }
}

#[test]
fn a_vision_profile_reports_kernels_not_empty_stages() {
    let p = bench_json(&["bench", "--model", "tiny", "--stage", "vit", "--steps", "1", "--warmup", "0", "--json", "--profile"]);
    let kernels = p["profile_gpu_median_ms"].as_object().unwrap_or_else(|| panic!("no profile in {p}"));
    assert!(kernels.iter().any(|(k, v)| k.starts_with("vit/") && v.as_f64().is_some_and(|ms| ms > 0.0)), "{kernels:?}");
    // Every dispatch is timed on its own, so the stage has no wall or GPU samples of its own: no
    // row with empty (NaN) medians.
    assert!(p["stages"].get("vit").is_none(), "{p}");
}
