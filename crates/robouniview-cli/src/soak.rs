//! Long runs: many control steps on one policy, watching resident memory and the GPU buffer
//! count (`robouniview soak`). Both must stay flat after the first steps.

use crate::synthetic::{synthetic_image, TINY_TOKENIZER};
use robouniview::camera::Camera;
use robouniview::error::Result;
use robouniview::internals::model::config::ModelConfig;
use robouniview::internals::tokenizer::PromptTokenizer;
use robouniview::internals::weights::Synthetic;
use robouniview::policy::{Observation, Policy, PolicyOptions};
use robouniview::preprocess::RgbImage;

/// Resident set size of this process in bytes (Linux; `None` elsewhere).
pub fn rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = s.split_whitespace().nth(1)?.parse().ok()?;
    Some(pages * 4096)
}

/// Peak resident set size (VmHWM) in bytes (Linux).
pub fn peak_rss_bytes() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

#[derive(Debug, Clone)]
pub struct SoakSample {
    pub step: usize,
    pub rss_bytes: u64,
    pub gpu_buffers: u64,
}

/// Run `steps` steps (a reset every `subtask` steps, instructions alternating), sampling every
/// `every` steps. `on_sample` sees each sample as it is taken (its error ends the run).
pub fn soak(
    policy: &mut Policy,
    steps: usize,
    every: usize,
    subtask: usize,
    mut on_sample: impl FnMut(&SoakSample) -> Result<()>,
) -> Result<Vec<SoakSample>> {
    let cams = (Camera::calvin_static(), Camera::example_gripper());
    let s_img = synthetic_image(200, 200, 0);
    let g_img = synthetic_image(84, 84, 1);
    let instructions = ["push the pink block to the left", "open the drawer", "turn on the led"];
    let mut obs_v = [0f32; 15];
    let mut samples = Vec::new();
    for step in 0..steps {
        if subtask > 0 && step % subtask == 0 {
            policy.reset();
        }
        obs_v[14] = if (step / 7) % 2 == 0 { 1.0 } else { -1.0 };
        obs_v[0] = (step % 100) as f32 * 0.01;
        let obs = Observation {
            rgb_static: RgbImage::new("static camera image", 200, 200, &s_img)?,
            rgb_gripper: RgbImage::new("gripper camera image", 84, 84, &g_img)?,
            calib_static: &cams.0,
            calib_gripper: &cams.1,
            robot_obs: &obs_v,
            instruction: instructions[(step / subtask.max(1)) % instructions.len()],
        };
        policy.step(&obs)?;
        if (step + 1) % every.max(1) == 0 || step + 1 == steps {
            let s = SoakSample { step: step + 1, rss_bytes: rss_bytes().unwrap_or(0), gpu_buffers: policy.gpu().buffers_created() };
            on_sample(&s)?;
            samples.push(s);
        }
    }
    Ok(samples)
}

/// The tiny configuration with synthetic weights (seconds to load).
pub fn tiny_policy(gpu: &robouniview::internals::gpu::GpuOptions) -> Result<Policy> {
    let tok = PromptTokenizer::from_json(TINY_TOKENIZER)?;
    Policy::from_source(&Synthetic { seed: 0 }, ModelConfig::tiny(), tok, &PolicyOptions { gpu: gpu.clone(), ..Default::default() })
}
