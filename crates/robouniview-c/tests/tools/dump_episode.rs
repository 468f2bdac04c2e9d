//! Writes a recorded episode (docs/fixtures.md, "Episode file") with its expected actions as the
//! flat little-endian file the C and C++ test programs read (`tests/c/episode.h`), so that no C
//! code parses safetensors:
//!
//! ```text
//! "RVEPISO1"  u32 steps
//! per step:   u32 reset
//!             u32 width, u32 height, width*height*3 bytes      static camera image
//!             u32 width, u32 height, width*height*3 bytes      gripper camera image
//!             f64[16] extrinsic, f64[9] intrinsic              static calibration, row-major
//!             f64[16] extrinsic, f64[9] intrinsic              gripper calibration
//!             f32[15] robot_obs
//!             u32 n, n bytes                                   instruction, UTF-8
//!             f32[7] expected action, f32 expected gripper_prob
//! ```
//!
//! `cargo run --release -p robouniview-c --bin robouniview-dump-episode -- EPISODE.safetensors OUT.bin`

use std::io::Write;

use safetensors::{Dtype, SafeTensors};

type Result<T> = std::result::Result<T, String>;

fn tensor<'a>(st: &'a SafeTensors<'a>, name: &str, dtype: Dtype) -> Result<(Vec<usize>, &'a [u8])> {
    let t = st.tensor(name).map_err(|e| format!("{name}: {e}"))?;
    if t.dtype() != dtype {
        return Err(format!("{name}: dtype {:?}, expected {dtype:?}", t.dtype()));
    }
    Ok((t.shape().to_vec(), t.data()))
}

fn u32_of(st: &SafeTensors, name: &str) -> Result<u32> {
    let (_, b) = tensor(st, name, Dtype::U32)?;
    let b: [u8; 4] = b.get(..4).and_then(|b| b.try_into().ok()).ok_or_else(|| format!("{name}: empty"))?;
    Ok(u32::from_le_bytes(b))
}

fn floats(st: &SafeTensors, name: &str, dtype: Dtype, count: usize, out: &mut Vec<u8>) -> Result<()> {
    let (shape, b) = tensor(st, name, dtype)?;
    let size = if dtype == Dtype::F64 { 8 } else { 4 };
    if shape.iter().product::<usize>() != count || b.len() != count * size {
        return Err(format!("{name}: shape {shape:?}, expected {count} values"));
    }
    out.extend_from_slice(b);
    Ok(())
}

fn run(episode: &str, out_path: &str) -> Result<()> {
    let bytes = std::fs::read(episode).map_err(|e| format!("{episode}: {e}"))?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| format!("{episode}: {e}"))?;
    let steps = u32_of(&st, "input.steps")?;
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(b"RVEPISO1");
    out.extend_from_slice(&steps.to_le_bytes());
    for s in 0..steps {
        let k = |x: &str| format!("input.step.{s}.{x}");
        let reset = match st.tensor(&k("reset")) {
            Ok(t) => u32::from(t.data().first() == Some(&1)),
            Err(_) => 0,
        };
        out.extend_from_slice(&reset.to_le_bytes());
        for cam in ["rgb_static", "rgb_gripper"] {
            let (shape, data) = tensor(&st, &k(cam), Dtype::U8)?;
            let [h, w, 3] = shape[..] else { return Err(format!("{}: shape {shape:?}, expected [H, W, 3]", k(cam))) };
            out.extend_from_slice(&(w as u32).to_le_bytes());
            out.extend_from_slice(&(h as u32).to_le_bytes());
            out.extend_from_slice(data);
        }
        for role in ["static", "gripper"] {
            floats(&st, &k(&format!("calib.{role}.extrinsic")), Dtype::F64, 16, &mut out)?;
            floats(&st, &k(&format!("calib.{role}.intrinsic")), Dtype::F64, 9, &mut out)?;
        }
        floats(&st, &k("robot_obs"), Dtype::F32, 15, &mut out)?;
        let (_, text) = tensor(&st, &k("instruction"), Dtype::U8)?;
        out.extend_from_slice(&(text.len() as u32).to_le_bytes());
        out.extend_from_slice(text);
        floats(&st, &format!("expected.step.{s}.action"), Dtype::F32, 7, &mut out)?;
        floats(&st, &format!("expected.step.{s}.gripper_prob"), Dtype::F32, 1, &mut out)?;
    }
    let mut f = std::fs::File::create(out_path).map_err(|e| format!("{out_path}: {e}"))?;
    f.write_all(&out).map_err(|e| format!("{out_path}: {e}"))?;
    println!("{out_path}: {steps} steps, {} bytes", out.len());
    Ok(())
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let [_, episode, out] = &args[..] else {
        eprintln!("usage: robouniview-dump-episode EPISODE.safetensors OUT.bin");
        std::process::exit(2);
    };
    if let Err(e) = run(episode, out) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
