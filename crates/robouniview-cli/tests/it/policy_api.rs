//! The robot-facing API on the tiny configuration with synthetic weights: bad input is an error
//! naming the input (never a panic), warnings are readable (truncation, an empty instruction, a
//! blind camera), a steady loop allocates no GPU buffer, the same inputs give bit-identical
//! actions, and a lost device is an error.

use robouniview::camera::Camera;
use robouniview::internals::gpu::GpuOptions;
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::tokenizer::PromptTokenizer;
use robouniview::internals::weights::Synthetic;
use robouniview::policy::{Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;
use robouniview_cli::synthetic::{synthetic_image, TINY_TOKENIZER};

fn policy(seed: u64) -> Policy {
    policy_with(seed, PolicyOptions::default())
}

fn policy_with(seed: u64, options: PolicyOptions) -> Policy {
    let tok = PromptTokenizer::from_json(TINY_TOKENIZER).unwrap();
    Policy::from_source(&Synthetic { seed }, ModelConfig::tiny(), tok, &options).unwrap()
}

struct Inputs {
    s: Vec<u8>,
    g: Vec<u8>,
    cs: Camera,
    cg: Camera,
    obs: [f32; 15],
}

fn inputs() -> Inputs {
    let mut obs = [0.1f32; 15];
    obs[14] = -1.0;
    Inputs {
        s: synthetic_image(200, 200, 0),
        g: synthetic_image(84, 84, 1),
        cs: Camera::calvin_static(),
        cg: Camera::example_gripper(),
        obs,
    }
}

fn observe<'a>(i: &'a Inputs, instruction: &'a str) -> Observation<'a> {
    Observation {
        rgb_static: RgbImage::new("static", 200, 200, &i.s).unwrap(),
        rgb_gripper: RgbImage::new("gripper", 84, 84, &i.g).unwrap(),
        calib_static: &i.cs,
        calib_gripper: &i.cg,
        robot_obs: &i.obs,
        instruction,
    }
}

#[test]
fn bad_inputs_are_named_errors() {
    let mut p = policy(1);
    let i = inputs();
    let err = |o: Observation, p: &mut Policy| p.step(&o).unwrap_err().to_string();

    let mut o = observe(&i, "open the drawer");
    let short = [0f32; 7];
    o.robot_obs = &short;
    let e = err(o, &mut p);
    assert!(e.contains("robot state") && e.contains("7") && e.contains("15"), "{e}");

    let mut nan = i.obs;
    nan[3] = f32::NAN;
    let mut o = observe(&i, "open the drawer");
    o.robot_obs = &nan;
    let e = err(o, &mut p);
    assert!(e.contains("robot state") && e.contains("NaN"), "{e}");

    let mut o = observe(&i, "open the drawer");
    o.rgb_gripper = RgbImage::new("gripper", 200, 200, &i.s).unwrap();
    let e = err(o, &mut p);
    assert!(e.contains("gripper camera") && e.contains("200x200") && e.contains("84x84"), "{e}");

    let mut bad_cam = i.cs.clone();
    bad_cam.intrinsic[1][1] = f64::INFINITY;
    let mut o = observe(&i, "open the drawer");
    o.calib_static = &bad_cam;
    let e = err(o, &mut p);
    assert!(e.contains("static camera") && e.contains("NaN or Inf"), "{e}");

    // After all that the policy still works, and no failed step advanced the history.
    assert_eq!(p.steps_since_reset(), 0);
    let a = p.step(&observe(&i, "open the drawer")).unwrap();
    assert!(a.as_array().iter().all(|v| v.is_finite()));
    assert_eq!(p.steps_since_reset(), 1);
}

#[test]
fn warnings_for_truncation_and_blind_cameras() {
    let mut p = policy(2);
    let i = inputs();
    let long = "push the pink block to the left and then ".repeat(6);
    let a = p.step(&observe(&i, &long)).unwrap();
    assert!(a.warnings.iter().any(|w| w.contains("truncated to 32")), "{:?}", a.warnings);

    // A whitespace-only instruction runs the authors' 3-token prompt, with a warning.
    let a = p.step(&observe(&i, " \t\n ")).unwrap();
    let said = a.warnings.iter().any(|w| w.contains("instruction is empty") && w.contains("`<image><|endofchunk|><|endoftext|>`"));
    assert!(said, "{:?}", a.warnings);
    assert_eq!(p.tokenize("   ").unwrap().len(), 3);

    // A gripper camera far away from the workspace sees none of the grid.
    let far = Camera::look_at([30.0, 30.0, 0.5], [31.0, 30.0, 0.5], [0.0, 0.0, 1.0], 75.0, 84, 84);
    let mut o = observe(&i, "open the drawer");
    o.calib_gripper = &far;
    let a = p.step(&o).unwrap();
    assert!(a.warnings.iter().any(|w| w.contains("gripper camera sees none")), "{:?}", a.warnings);
    assert!(a.as_array().iter().all(|v| v.is_finite()));
}

/// One device of its own for both checks that need one (each such device compiles every kernel
/// again): the buffer count, then losing it. The second run is on the binary's shared device.
#[test]
fn steady_loop_allocates_nothing_is_deterministic_and_a_lost_device_is_an_error() {
    let i = inputs();
    let run = |p: &mut Policy, steps: usize| -> (Vec<[f32; 7]>, u64, u64) {
        let mut actions = Vec::new();
        let first = p.step(&observe(&i, "open the drawer")).unwrap();
        actions.push(first.as_array());
        let before = p.gpu().buffers_created();
        for s in 1..steps {
            if s == 15 {
                p.reset();
            }
            actions.push(p.step(&observe(&i, "open the drawer")).unwrap().as_array());
        }
        (actions, before, p.gpu().buffers_created())
    };
    // Counts the buffers its device creates: a device no other test uses.
    let mut own = policy_with(3, PolicyOptions { gpu: GpuOptions { own_device: true, ..Default::default() }, ..Default::default() });
    let (a, before, after) = run(&mut own, 30);
    assert_eq!(before, after, "GPU buffers were created during steady-state steps");
    let (b, _, _) = run(&mut policy(3), 30);
    let bits = |v: &Vec<[f32; 7]>| v.iter().flat_map(|a| a.iter().map(|x| x.to_bits())).collect::<Vec<_>>();
    assert_eq!(bits(&a), bits(&b), "two runs with the same inputs differ");
    // The history changes the output: step 2 differs from step 1 although the inputs are equal.
    assert_ne!(a[0], a[1]);
    // After reset (step 15) the first output repeats step 0's.
    assert_eq!(a[15], a[0]);

    // A lost device is an error, not a panic (the device is this test's own: the other tests of
    // this binary share theirs).
    own.lose_device_for_tests();
    let err = own.step(&observe(&i, "open the drawer")).unwrap_err();
    assert!(matches!(err, robouniview::Error::DeviceLost(_)), "{err}");
    assert!(err.to_string().contains("load it again"), "{err}");
}

/// `bench --save-weights`: the synthetic weights written to a file load (configuration and
/// tokenizer from its metadata, every check of a real checkpoint) and give the actions of the
/// synthetic source they came from, bit for bit.
#[test]
fn saved_synthetic_weights_load_as_a_file_and_act_the_same() {
    let dir = std::env::temp_dir().join(format!("robouniview-save-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("tiny.safetensors");
    let path = path.to_str().unwrap();
    let bytes = robouniview_cli::save_weights::save_synthetic(&ModelConfig::tiny(), 4, TINY_TOKENIZER, path).unwrap();
    assert_eq!(std::fs::metadata(path).unwrap().len(), bytes);
    // A weight file as `verify` and the load see one: its format, and every check with no warning.
    let file = robouniview::internals::weights::SafetensorsFile::open(path).unwrap();
    assert_eq!(robouniview_cli::verify::file_format(&file), "weights");
    let check = robouniview::policy::check_weights(path, None).unwrap();
    assert!(check.warnings.is_empty(), "{:?}", check.warnings);
    let mut from_file = Policy::load(path, None, &PolicyOptions::default()).unwrap();
    let mut synthetic = policy(4);
    let i = inputs();
    for instruction in ["open the drawer", "push the blue block to the left"] {
        let a = from_file.step(&observe(&i, instruction)).unwrap().as_array();
        let b = synthetic.step(&observe(&i, instruction)).unwrap().as_array();
        assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "{instruction}");
    }
    // A path that cannot be written is an error naming it, and leaves no temporary file.
    let bad = dir.join("missing").join("x.safetensors");
    let err = robouniview_cli::save_weights::save_synthetic(&ModelConfig::tiny(), 4, TINY_TOKENIZER, bad.to_str().unwrap()).unwrap_err();
    assert!(err.to_string().contains("x.safetensors"), "{err}");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    std::fs::remove_dir_all(&dir).unwrap();
}
