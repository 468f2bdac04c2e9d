//! Recorded episodes (`docs/fixtures.md`, "Policy weights and episode fixtures"): per step both
//! camera images, both calibrations, the robot state, the instruction and a reset flag. Read
//! by `robouniview run` (replay) and `verify` (with expected actions).

use robouniview::camera::Camera;
use robouniview::error::{Error, Result};
use robouniview::internals::tokenizer::PromptTokenizer;
use robouniview::internals::weights::SafetensorsFile;

/// The step count `input.steps` (U32 `[1]`) of an episode or decoder fixture.
pub fn steps(f: &SafetensorsFile) -> Result<usize> {
    let (d, _, b) = f.raw("input.steps")?;
    if d != safetensors::Dtype::U32 || b.len() != 4 {
        return Err(Error::TensorDtype { name: "input.steps".into(), expected: "U32 [1]".into(), found: format!("{d:?}") });
    }
    Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
}

/// A U32 tensor (token ids).
pub fn u32s(f: &SafetensorsFile, key: &str) -> Result<Vec<u32>> {
    let (d, _, b) = f.raw(key)?;
    if d != safetensors::Dtype::U32 {
        return Err(Error::TensorDtype { name: key.into(), expected: "U32".into(), found: format!("{d:?}") });
    }
    Ok(b.chunks_exact(4).map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Step `s`'s instruction (UTF-8 bytes).
pub fn instruction(f: &SafetensorsFile, s: usize) -> Result<String> {
    let key = format!("input.step.{s}.instruction");
    let (_, bytes) = f.u8_any(&key)?;
    String::from_utf8(bytes.to_vec()).map_err(|_| Error::Format { path: f.path().into(), message: format!("{key} is not UTF-8") })
}

/// Whether step `s` starts a new subtask.
pub fn reset_flag(f: &SafetensorsFile, s: usize) -> Result<bool> {
    let key = format!("input.step.{s}.reset");
    Ok(f.contains(&key) && f.u8_any(&key)?.1.first() == Some(&1))
}

/// The tokenizer a fixture embeds in its metadata.
pub fn tokenizer_of(f: &SafetensorsFile) -> Result<PromptTokenizer> {
    match f.metadata().get("robouniview.tokenizer") {
        Some(j) => PromptTokenizer::from_json(j),
        None => Err(Error::Format { path: f.path().into(), message: "metadata has no robouniview.tokenizer".into() }),
    }
}

pub struct Episode {
    pub file: SafetensorsFile,
    pub steps: usize,
}

/// One recorded step, owned.
pub struct RecordedStep {
    pub rgb_static: (usize, usize, Vec<u8>),
    pub rgb_gripper: (usize, usize, Vec<u8>),
    pub calib_static: Camera,
    pub calib_gripper: Camera,
    pub robot_obs: Vec<f32>,
    pub instruction: String,
    pub reset: bool,
}

impl RecordedStep {
    /// The step as the policy's input (borrows this step's buffers).
    pub fn observation(&self) -> Result<robouniview::policy::Observation<'_>> {
        use robouniview::preprocess::RgbImage;
        Ok(robouniview::policy::Observation {
            rgb_static: RgbImage::new("static camera image", self.rgb_static.0, self.rgb_static.1, &self.rgb_static.2)?,
            rgb_gripper: RgbImage::new("gripper camera image", self.rgb_gripper.0, self.rgb_gripper.1, &self.rgb_gripper.2)?,
            calib_static: &self.calib_static,
            calib_gripper: &self.calib_gripper,
            robot_obs: &self.robot_obs,
            instruction: &self.instruction,
        })
    }
}

impl Episode {
    pub fn open(path: &str) -> Result<Self> {
        Self::from_file(SafetensorsFile::open(path)?)
    }

    pub fn from_file(file: SafetensorsFile) -> Result<Self> {
        let steps = steps(&file)?;
        Ok(Self { file, steps })
    }

    pub fn step(&self, s: usize) -> Result<RecordedStep> {
        let f = &self.file;
        let k = |x: &str| format!("input.step.{s}.{x}");
        let image = |x: &str| -> Result<(usize, usize, Vec<u8>)> {
            let (w, h, data) = f.rgb(&k(x))?;
            Ok((w, h, data.to_vec()))
        };
        let rgb_static = image("rgb_static")?;
        let rgb_gripper = image("rgb_gripper")?;
        let cam = |role: &str, (w, h): (usize, usize)| -> Result<Camera> {
            Ok(Camera {
                extrinsic: f.f64_matrix::<4, 4>(&k(&format!("calib.{role}.extrinsic")))?,
                intrinsic: f.f64_matrix::<3, 3>(&k(&format!("calib.{role}.intrinsic")))?,
                width: w,
                height: h,
            })
        };
        Ok(RecordedStep {
            calib_static: cam("static", (rgb_static.0, rgb_static.1))?,
            calib_gripper: cam("gripper", (rgb_gripper.0, rgb_gripper.1))?,
            rgb_static,
            rgb_gripper,
            robot_obs: f.f32_any(&k("robot_obs"))?.1,
            instruction: instruction(f, s)?,
            reset: reset_flag(f, s)?,
        })
    }
}
