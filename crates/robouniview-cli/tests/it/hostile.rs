//! Hostile inputs on the tiny model (the classes, one test each): files that used to
//! panic, exhaust memory or pass `verify` and then fail `run` are errors from both alike; a
//! broken model's non-finite internals are an error naming the first stage, never a finite
//! action, and a failed step leaves the history as it was; camera sizes must be the model's;
//! tokenizer padding and truncation are switched off and said so; `verify` checks every
//! documented fixture tensor and reports a malformed one per stage; `bench` refuses sizes that
//! do not fit before allocating them.
use crate::common;

use common::{repo_path, Tensors};
use robouniview::camera::Camera;
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::tokenizer::PromptTokenizer;
use robouniview::internals::weights::Synthetic;
use robouniview::policy::{check_weights, Action, Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;
use robouniview::Error;
use robouniview_cli::synthetic::{synthetic_image, TINY_TOKENIZER};
use robouniview_cli::verify::{verify_file, verify_path, StageReport, VerifyOptions};

const WEIGHTS: &str = "tests/fixtures/policy_tiny.safetensors";

struct Inputs {
    s: Vec<u8>,
    g: Vec<u8>,
    cs: Camera,
    cg: Camera,
    obs: [f32; 15],
}

fn inputs() -> Inputs {
    let mut obs = [0.05f32; 15];
    obs[14] = 1.0;
    Inputs {
        s: synthetic_image(200, 200, 0),
        g: synthetic_image(84, 84, 1),
        cs: Camera::calvin_static(),
        cg: Camera::example_gripper(),
        obs,
    }
}

fn observe<'a>(i: &'a Inputs, obs: &'a [f32]) -> Observation<'a> {
    Observation {
        rgb_static: RgbImage::new("static", 200, 200, &i.s).unwrap(),
        rgb_gripper: RgbImage::new("gripper", 84, 84, &i.g).unwrap(),
        calib_static: &i.cs,
        calib_gripper: &i.cg,
        robot_obs: obs,
        instruction: "push the pink block to the left",
    }
}

fn synthetic_policy(tokenizer: &str) -> Policy {
    let tok = PromptTokenizer::from_json(tokenizer).unwrap();
    Policy::from_source(&Synthetic { seed: 5 }, ModelConfig::tiny(), tok, &PolicyOptions::default()).unwrap()
}

fn bits(a: &Action) -> Vec<u32> {
    a.as_array().iter().chain(std::iter::once(&a.gripper_prob)).map(|v| v.to_bits()).collect()
}

#[test]
fn verify_and_run_accept_and_reject_the_same_weight_files() {
    let ctx = common::context();
    let config =
        |section: &'static str, field: &'static str, value: &'static str| move |t: &mut Tensors| t.set_config(section, field, value);
    // (file name, edit of the tiny weight file, the error both must give or None for a load).
    type Case = (&'static str, Box<dyn Fn(&mut Tensors)>, Option<&'static str>);
    let cases: Vec<Case> = vec![
        ("window_2_58", Box::new(config("policy", "window", "288230376151711744")), Some("`policy.window` = 288230376151711744")),
        ("window_3000", Box::new(config("policy", "window", "3000")), Some("`policy.window` = 3000")),
        ("petr_image_2_31", Box::new(config("petr", "image_size", "2147483648")), Some("`petr.image_size` = 2147483648")),
        ("image_1e5", Box::new(config("vision", "image_size", "100000")), Some("`vision.image_size` = 100000")),
        ("width_0", Box::new(config("vision", "width", "0")), Some("`vision.width` = 0")),
        ("ln_eps_negative", Box::new(config("decoder", "ln_eps", "-1.0")), Some("`decoder.ln_eps` = -1")),
        ("contradiction", Box::new(config("policy", "lstm_hidden", "48")), Some("lm_head.rnn.weight_hh_l0")),
        (
            "zero_d_tensor",
            Box::new(|t: &mut Tensors| {
                let x = t.get_mut("lm_head.embed_state.bias");
                x.2 = vec![];
                x.3.truncate(4);
            }),
            Some("tensor `lm_head.embed_state.bias` has shape [], expected [64]"),
        ),
        ("nan", Box::new(|t: &mut Tensors| t.fill_f32("perceiver.latents", f32::NAN)), Some("`perceiver.latents` contains NaN")),
        ("extra", Box::new(|t: &mut Tensors| t.tensors.push(("stray.tensor".into(), safetensors::Dtype::F32, vec![1], vec![0; 4]))), None),
        // Finite weights pass every load check; the step's guard catches them (next test).
        ("huge_conv", Box::new(|t: &mut Tensors| t.fill_f32("vision_encoder.visual.conv1.weight", 3e37)), None),
    ];
    for (name, edit, error) in cases {
        let mut t = Tensors::read(WEIGHTS);
        edit(&mut t);
        let path = t.write(&format!("{name}.safetensors"));
        let checked = check_weights(&path, None).map_err(|e| e.to_string());
        let loaded = Policy::load(&path, None, &PolicyOptions::default()).map_err(|e| e.to_string());
        let verified = verify_path(&ctx, &path, &VerifyOptions::default()).map_err(|e| e.to_string());
        match error {
            Some(want) => {
                let e = loaded.as_ref().err().unwrap_or_else(|| panic!("{name}: loaded"));
                assert!(e.contains(want), "{name}: {e}");
                assert_eq!(checked.as_ref().err(), Some(e), "{name}: verify's check and the load disagree");
                assert_eq!(verified.as_ref().err(), Some(e), "{name}: verify and the load disagree");
            }
            None => {
                let p = loaded.unwrap_or_else(|e| panic!("{name}: {e}"));
                let check = checked.unwrap();
                assert_eq!(check.warnings, p.load_warnings(), "{name}");
                let report = verified.unwrap();
                assert!(report.reports.iter().all(|r| r.pass), "{name}");
                assert_eq!(report.warnings, p.load_warnings(), "{name}");
                if name == "extra" {
                    assert!(report.warnings.iter().any(|w| w.contains("`stray.tensor`")), "{:?}", report.warnings);
                }
            }
        }
    }
}

#[test]
fn non_finite_internals_are_errors_naming_the_first_stage() {
    let i = inputs();
    // Finite weights that overflow their stage (3e37, the largest f32); the maths after it
    // (LayerNorm, max-pool, sigmoid, tanh, ReLU) would otherwise hide the infinity from the action.
    let max = f32::MAX;
    for (tensors, value, stage) in [
        (&["vision_encoder.visual.conv1.weight"][..], 3e37, "media"),
        (&["lang_encoder.transformer.blocks.0.mlp.mlp_down.weight"], 3e37, "decoder hidden state"),
        (&["lm_head.embed_state.weight"], 3e37, "LSTM input"),
        (&["lm_head.rnn.weight_ih_l0"], 3e37, "LSTM gates"),
        // relu(max + x) * max overflows in the second layer.
        (&["lm_head.actions.mlp.0.bias", "lm_head.actions.mlp.2.weight"], max, "action heads"),
    ] {
        let tensor = tensors.join(", ");
        let mut t = Tensors::read(WEIGHTS);
        for name in tensors {
            t.fill_f32(name, value);
        }
        let path = t.write("huge.safetensors");
        let mut p = Policy::load(&path, None, &PolicyOptions::default()).unwrap();
        for _ in 0..2 {
            match p.step(&observe(&i, &i.obs)) {
                Err(Error::NonFiniteStep { stage: first, .. }) => assert!(first.starts_with(stage), "{tensor}: first stage {first}"),
                Err(e) => panic!("{tensor}: {e}"),
                Ok(a) => panic!("{tensor}: a finite action {:?} from non-finite internals", a.as_array()),
            }
            assert_eq!(p.steps_since_reset(), 0, "{tensor}: a failed step advanced the history");
        }
    }
}

#[test]
fn a_failed_step_leaves_the_history_as_it_was() {
    let i = inputs();
    let obs = |s: usize| {
        let mut o = i.obs;
        o[0] = s as f32 * 0.03;
        o[14] = if s % 5 < 2 { -1.0 } else { 1.0 };
        o
    };
    let mut reference = synthetic_policy(TINY_TOKENIZER);
    let want: Vec<Vec<u32>> = (0..17).map(|s| bits(&reference.step(&observe(&i, &obs(s))).unwrap())).collect();
    let mut p = synthetic_policy(TINY_TOKENIZER);
    // A finite but absurd arm state overflows the state embedding: step 4 fills the history,
    // step 14 runs past the 12-step window (the shifted history).
    let mut absurd = i.obs;
    absurd[..6].fill(3e38);
    for (s, w) in want.iter().enumerate() {
        if s == 4 || s == 14 {
            let e = p.step(&observe(&i, &absurd)).unwrap_err();
            assert!(matches!(&e, Error::NonFiniteStep { stage, .. } if stage.starts_with("LSTM input")), "{e}");
            assert!(e.to_string().contains("history did not advance"), "{e}");
            assert_eq!(p.steps_since_reset(), s);
        }
        assert_eq!(&bits(&p.step(&observe(&i, &obs(s))).unwrap()), w, "step {s} differs after a failed step");
    }
}

#[test]
fn images_and_calibrations_must_be_the_model_camera_size() {
    let mut p = synthetic_policy(TINY_TOKENIZER);
    let i = inputs();
    let small = synthetic_image(100, 100, 0);
    let cam = Camera::look_at([2.87, -2.17, 2.56], [-0.03, -0.03, 0.39], [0.4, 0.23, 0.89], 10.0, 100, 100);
    let mut o = observe(&i, &i.obs);
    o.rgb_static = RgbImage::new("static", 100, 100, &small).unwrap();
    o.calib_static = &cam;
    let e = p.step(&o).unwrap_err().to_string();
    assert!(e.contains("static camera") && e.contains("`cameras.static` is 200x200") && e.contains("100x100"), "{e}");
    let mut mirrored = Camera::example_gripper();
    mirrored.intrinsic[0][0] = -mirrored.intrinsic[0][0];
    let mut o = observe(&i, &i.obs);
    o.calib_gripper = &mirrored;
    let e = p.step(&o).unwrap_err().to_string();
    assert!(e.contains("gripper camera") && e.contains("focal lengths"), "{e}");
    assert_eq!(p.steps_since_reset(), 0);
}

#[test]
fn tokenizer_padding_and_truncation_are_switched_off_with_a_warning() {
    let mut json: serde_json::Value = serde_json::from_str(TINY_TOKENIZER).unwrap();
    json["padding"] = serde_json::json!({"strategy": {"Fixed": 32}, "direction": "Right", "pad_to_multiple_of": null,
        "pad_id": 482, "pad_type_id": 0, "pad_token": "<PAD>"});
    json["truncation"] = serde_json::json!({"direction": "Right", "max_length": 6, "strategy": "LongestFirst", "stride": 0});
    let padded = json.to_string();
    let mut plain = synthetic_policy(TINY_TOKENIZER);
    let mut p = synthetic_policy(&padded);
    let w = p.load_warnings();
    assert!(w.iter().any(|w| w.contains("padding settings") && w.contains("<PAD>") && w.contains("never padded")), "{w:?}");
    assert!(w.iter().any(|w| w.contains("truncation settings") && w.contains("max_length 6")), "{w:?}");
    assert!(plain.load_warnings().is_empty(), "{:?}", plain.load_warnings());
    let instruction = "push the pink block to the left";
    assert_eq!(p.tokenize(instruction).unwrap(), plain.tokenize(instruction).unwrap());
    assert_eq!(p.tokenize(instruction).unwrap().len(), 10);
    let i = inputs();
    assert_eq!(bits(&p.step(&observe(&i, &i.obs)).unwrap()), bits(&plain.step(&observe(&i, &i.obs)).unwrap()));
}

fn stage<'a>(reports: &'a [StageReport], name: &str) -> &'a StageReport {
    reports.iter().find(|r| r.stage.split(' ').next() == Some(name)).unwrap_or_else(|| panic!("stage {name} not reported"))
}

#[test]
fn verify_checks_every_documented_fixture_tensor_and_reports_bad_ones_per_stage() {
    let ctx = common::context();
    let mut t = Tensors::read("tests/fixtures/uvformer_tiny.safetensors");
    t.get_mut("expected.behind").3[17] ^= 1;
    let depth = t.get_mut("expected.cam.static.depth");
    let v = f64::from_le_bytes(depth.3[8..16].try_into().unwrap());
    depth.3[8..16].copy_from_slice(&(v * (1.0 + 1e-9)).to_le_bytes());
    let self0 = t.get_mut("expected.uvformer.layer.0.self");
    let v = f32::from_le_bytes(self0.3[0..4].try_into().unwrap());
    self0.3[0..4].copy_from_slice(&(v + 0.5).to_le_bytes());
    t.get_mut("expected.uvformer.layer.1").2 = vec![400, 32, 2];
    let reports = verify_file(&ctx, &t.write("uvformer_bad.safetensors")).expect("a malformed expected tensor does not stop the file");
    for failed in ["behind", "cam.static.depth", "uvformer.layer.0.self", "uvformer.layer.1"] {
        assert!(!stage(&reports, failed).pass, "{failed} passed: {}", stage(&reports, failed).line());
    }
    let line = stage(&reports, "uvformer.layer.1").line();
    assert!(line.contains("`expected.uvformer.layer.1` has shape [400, 32, 2], expected [400, 64]"), "{line}");
    for fine in ["cam.static.uv", "cam.gripper.depth", "ref_valid", "uvformer.layer.0", "uvformer.layer.1.self", "media"] {
        assert!(stage(&reports, fine).pass, "{}", stage(&reports, fine).line());
    }

    // A 0-d tensor where the decoder fixture has its media input is an error naming it.
    let mut d = Tensors::read("tests/fixtures/decoder_tiny.safetensors");
    let media = d.get_mut("input.step.0.media");
    media.2 = vec![];
    media.3.truncate(4);
    let e = verify_file(&ctx, &d.write("decoder_0d.safetensors")).unwrap_err().to_string();
    assert!(e.contains("input.step.0.media") && e.contains("shape []"), "{e}");
}

#[test]
fn verify_checks_the_episode_validity_per_step() {
    let mut t = Tensors::read("tests/fixtures/episode_tiny.safetensors");
    t.get_mut("expected.step.3.valid").3[123] ^= 1;
    let pooled = t.get_mut("expected.step.5.pooled");
    pooled.2 = vec![];
    pooled.3.truncate(4);
    let options = VerifyOptions { weights: Some(repo_path(WEIGHTS)), ..Default::default() };
    let report = verify_path(&common::context(), &t.write("episode_bad.safetensors"), &options).unwrap();
    let valid = stage(&report.reports, "valid");
    assert!(!valid.pass && valid.mismatches == Some(1), "{}", valid.line());
    let pooled = stage(&report.reports, "pooled");
    assert!(!pooled.pass && pooled.line().contains("expected.step.5.pooled"), "{}", pooled.line());
    for fine in ["media", "feature", "lstm_out", "action.arm", "action.gripper"] {
        assert!(stage(&report.reports, fine).pass, "{}", stage(&report.reports, fine).line());
    }
}

#[test]
fn bench_refuses_sizes_that_do_not_fit_before_allocating() {
    use robouniview_cli::bench::{bench_matmul, bench_model, ModelChoice};
    let ctx = common::context();
    let rss = || robouniview_cli::soak::rss_bytes().unwrap_or(0);
    let before = rss();
    for shape in [(100_000, 100_000, 100_000), (1 << 33, 1 << 33, 8), (8, 1 << 62, 8)] {
        let e = bench_matmul(&ctx, shape, 1, 0, Default::default()).expect_err("refused").to_string();
        assert!(e.contains("is too large"), "{shape:?}: {e}");
    }
    assert!(rss() < before + (256 << 20), "host memory grew by {} MB", (rss() - before) >> 20);
    let e = bench_model(&ctx, &ModelChoice::Tiny, &[], 1, 0, 0, false, Default::default()).expect_err("no stage").to_string();
    assert!(e.contains("--stage") && e.contains("names no stage"), "{e}");
}
