//! The Rust side of the C API's overhead measurement (docs/embedding.md, "Overhead"): the same
//! steady-state loop as `test_c_api WEIGHTS EPISODE.bin --bench N`, through the runtime's
//! `Policy::step` directly, reporting wall time around the step minus its own `latency_ms`.
//! The C API's cost is the difference between the two programs' numbers.
//!
//! `cargo run --release -p robouniview-c --example rust_step_overhead -- WEIGHTS EPISODE.safetensors [STEPS]`

use robouniview::camera::Camera;
use robouniview::policy::{Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;
use safetensors::SafeTensors;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    if args.len() < 3 {
        eprintln!("usage: rust_step_overhead WEIGHTS EPISODE.safetensors [STEPS]");
        std::process::exit(2);
    }
    let steps: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(200);
    let bytes = std::fs::read(&args[2])?;
    let st = SafeTensors::deserialize(&bytes)?;
    let k = |x: &str| format!("input.step.0.{x}");
    let image = |name: &str| -> Result<(usize, usize, Vec<u8>), Box<dyn std::error::Error>> {
        let t = st.tensor(&k(name))?;
        Ok((t.shape()[1], t.shape()[0], t.data().to_vec()))
    };
    let matrix = |name: &str, n: usize| -> Result<Vec<f64>, Box<dyn std::error::Error>> {
        let t = st.tensor(&k(name))?;
        Ok(t.data().chunks_exact(8).take(n).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8]))).collect())
    };
    let camera = |role: &str, (w, h): (usize, usize)| -> Result<Camera, Box<dyn std::error::Error>> {
        let e = matrix(&format!("calib.{role}.extrinsic"), 16)?;
        let i = matrix(&format!("calib.{role}.intrinsic"), 9)?;
        let mut cam = Camera { extrinsic: [[0.0; 4]; 4], intrinsic: [[0.0; 3]; 3], width: w, height: h };
        for r in 0..4 {
            cam.extrinsic[r].copy_from_slice(&e[4 * r..4 * r + 4]);
        }
        for r in 0..3 {
            cam.intrinsic[r].copy_from_slice(&i[3 * r..3 * r + 3]);
        }
        Ok(cam)
    };
    let (s, g) = (image("rgb_static")?, image("rgb_gripper")?);
    let (cs, cg) = (camera("static", (s.0, s.1))?, camera("gripper", (g.0, g.1))?);
    let robot_obs: Vec<f32> =
        st.tensor(&k("robot_obs"))?.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let instruction = String::from_utf8(st.tensor(&k("instruction"))?.data().to_vec())?;

    let mut policy = Policy::load(&args[1], None, &PolicyOptions::default())?;
    let obs = Observation {
        rgb_static: RgbImage::new("static camera image", s.0, s.1, &s.2)?,
        rgb_gripper: RgbImage::new("gripper camera image", g.0, g.1, &g.2)?,
        calib_static: &cs,
        calib_gripper: &cg,
        robot_obs: &robot_obs,
        instruction: &instruction,
    };
    let mut overhead = Vec::with_capacity(steps);
    let mut latency = Vec::with_capacity(steps);
    // Past the 12-step window first (the steady state), as `robouniview bench` times it.
    for i in 0..steps + 20 {
        let t0 = std::time::Instant::now();
        let a = policy.step(&obs)?;
        let wall = t0.elapsed().as_secs_f64() * 1e3;
        if i >= 20 {
            overhead.push((wall - a.latency_ms) * 1e3);
            latency.push(a.latency_ms);
        }
    }
    overhead.sort_by(f64::total_cmp);
    latency.sort_by(f64::total_cmp);
    let p = |v: &[f64], q: f64| v[((v.len() - 1) as f64 * q) as usize];
    println!(
        "Rust Policy::step: {steps} steps, latency_ms median {:.2} ms; wall - latency_ms: median {:.1} us, p90 {:.1} us, min {:.1} us",
        p(&latency, 0.5),
        p(&overhead, 0.5),
        p(&overhead, 0.9),
        overhead[0]
    );
    Ok(())
}
