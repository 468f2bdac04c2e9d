//! The Rust side of `bench/step_overhead.py`: the same steady-state loop through the Rust API,
//! timing each `Policy::step` call from the caller as the Python script does, so that the gap
//! between the caller's wall-clock time and `Action::latency_ms` can be compared.
//!
//! cargo run --release -p robouniview-py --example rust_step_timing -- [WEIGHTS] [STEPS]

use std::time::Instant;

use robouniview::camera::Camera;
use robouniview::policy::{Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
}

fn main() -> robouniview::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let weights = args.get(1).map(String::as_str).unwrap_or("tests/fixtures/policy_tiny.safetensors");
    let steps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(200);
    let mut policy = Policy::load(weights, None, &PolicyOptions::default())?;
    let (cs, cg) = (Camera::calvin_static(), Camera::example_gripper());
    // Any pixels do: the step's cost does not depend on them.
    let image = |w: usize, h: usize| (0..w * h * 3).map(|i| (i * 7919 % 251) as u8).collect::<Vec<u8>>();
    let (s, g) = (image(cs.width, cs.height), image(cg.width, cg.height));
    let mut obs = [0f32; 15];
    obs[14] = 1.0;
    let (mut wall, mut rust) = (Vec::new(), Vec::new());
    for step in 0..20 + steps {
        let observation = Observation {
            rgb_static: RgbImage::new("static camera image", cs.width, cs.height, &s)?,
            rgb_gripper: RgbImage::new("gripper camera image", cg.width, cg.height, &g)?,
            calib_static: &cs,
            calib_gripper: &cg,
            robot_obs: &obs,
            instruction: "push the pink block to the left",
        };
        let t0 = Instant::now();
        let action = policy.step(&observation)?;
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        if step >= 20 {
            wall.push(ms);
            rust.push(action.latency_ms);
        }
    }
    let gap: Vec<f64> = wall.iter().zip(&rust).map(|(w, r)| w - r).collect();
    println!(
        "rust caller: step {:.3} ms, latency_ms {:.3} ms, caller gap median {:.1} us ({steps} steps)",
        median(wall),
        median(rust),
        median(gap) * 1e3
    );
    Ok(())
}
