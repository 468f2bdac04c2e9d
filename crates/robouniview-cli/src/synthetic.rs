//! Synthetic inputs for benchmarks, the soak test and API tests: deterministic camera images and
//! the committed tiny tokenizer (used with synthetic weights, where no checkpoint is at hand).

use robouniview::camera::Camera;
use robouniview::error::Result;
use robouniview::policy::Observation;
use robouniview::preprocess::RgbImage;

/// The tokenizer used with synthetic weights (the committed tiny BPE; any prompt tokenises).
pub const TINY_TOKENIZER: &str = include_str!("../../../weights/tokenizer_tiny.json");

/// Deterministic test images of the camera sizes (smooth colour ramps with a pattern).
pub fn synthetic_image(w: usize, h: usize, seed: usize) -> Vec<u8> {
    let mut v = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            v.push(((x * 255) / w.max(1)) as u8);
            v.push(((y * 255) / h.max(1)) as u8);
            v.push((((x / 7 + y / 5 + seed) % 2) * 200 + 20) as u8);
        }
    }
    v
}

/// One synthetic control step's inputs, as the step benchmarks use them: CALVIN's static camera
/// and the example gripper camera with their deterministic images, an open gripper, one
/// instruction.
pub struct SyntheticStep {
    pub cams: (Camera, Camera),
    static_img: Vec<u8>,
    gripper_img: Vec<u8>,
    robot_obs: [f32; 15],
}

impl Default for SyntheticStep {
    fn default() -> Self {
        let cams = (Camera::calvin_static(), Camera::example_gripper());
        let static_img = synthetic_image(cams.0.width, cams.0.height, 0);
        let gripper_img = synthetic_image(cams.1.width, cams.1.height, 1);
        let mut robot_obs = [0f32; 15];
        robot_obs[14] = 1.0;
        Self { cams, static_img, gripper_img, robot_obs }
    }
}

impl SyntheticStep {
    pub fn observation(&self) -> Result<Observation<'_>> {
        let (s, g) = &self.cams;
        Ok(Observation {
            rgb_static: RgbImage::new("static camera image", s.width, s.height, &self.static_img)?,
            rgb_gripper: RgbImage::new("gripper camera image", g.width, g.height, &self.gripper_img)?,
            calib_static: s,
            calib_gripper: g,
            robot_obs: &self.robot_obs,
            instruction: "push the pink block to the left",
        })
    }
}
