//! The robot-facing runtime: [`Policy::load`] once, [`Policy::step`] every control step,
//! [`Policy::reset`] at the start of each subtask.
//!
//! Everything GPU-side is built at load: weights, activation buffers, and the dispatch plans
//! (one per prompt length 1..=32 for the decoder, one per history length for the LSTM head), so
//! a step allocates no GPU buffer. A step uploads the images, reference points, prompt
//! embeddings and robot state, records the media, decoder and head plans into one command
//! encoder, submits once and reads back 7 floats.

use std::time::Instant;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuOptions, GpuTensor, Plan, PlanBuilder, Readback};
use crate::model::config::ModelConfig;
use crate::model::decoder::{Decoder, HiddenLayers, MAX_TOKENS};
use crate::model::media::MediaEncoder;
use crate::model::policy_head::{PolicyHead, ARM_DIMS};
use crate::model::{Loader, WeightStorage};
use crate::preprocess::{CameraPreprocessor, RgbImage};
use crate::tokenizer::PromptTokenizer;
use crate::weights::{SafetensorsFile, TensorSpec, WeightSource};

/// Relative tolerance of float outputs with f16 weights (a weight file in f16, or any weights
/// stored as f16 on the GPU): half precision keeps 11 significant bits (rounding 2^-11 = 4.9e-4
/// per weight); through the 4-layer LSTM and its 12-step re-run that grows to the 2e-2 measured
/// on `lstm_out` of the tiny episode, so 5e-2 passes f16 rounding and still fails a wrong tensor
/// (errors of order 1). Token ids and gripper decisions stay exact.
pub const F16_REL_TOL: f64 = 5e-2;

/// Length of CALVIN's `robot_obs`.
pub const ROBOT_OBS_LEN: usize = 15;

#[derive(Debug, Clone, Default)]
pub struct PolicyOptions {
    pub gpu: GpuOptions,
    /// Override the configuration's choice of decoder hidden state (docs/model.md §6).
    pub hidden_layers: Option<HiddenLayers>,
    /// Record GPU timestamps per stage (benchmarks; see [`Policy::stage_gpu_ms`]).
    pub timestamps: bool,
    /// How the matmul weights are stored on the GPU: f32 (default) or f16 (half the weight
    /// memory and traffic, f32 accumulation; floats then agree with the f32 reference to
    /// [`F16_REL_TOL`], not 1e-4). Works on every adapter.
    pub weight_storage: WeightStorage,
}

/// Host-side time of the last step's parts, in milliseconds.
#[derive(Debug, Clone, Default)]
pub struct StepTimings {
    /// Resize + normalise both images.
    pub preprocess_ms: f64,
    /// Reference points from the calibrations.
    pub cameras_ms: f64,
    /// Tokenise (cached), gather embeddings, upload the state.
    pub text_ms: f64,
    /// Record, submit, wait and read back.
    pub gpu_ms: f64,
}

/// One control step's input.
pub struct Observation<'a> {
    pub rgb_static: RgbImage<'a>,
    pub rgb_gripper: RgbImage<'a>,
    pub calib_static: &'a Camera,
    pub calib_gripper: &'a Camera,
    /// CALVIN `robot_obs` (15 values): tcp position (3), euler angles (3), gripper width,
    /// 7 joint angles, gripper action (+1 open / -1 closed).
    pub robot_obs: &'a [f32],
    pub instruction: &'a str,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Action {
    /// Relative end-effector action in [-1, 1] (tanh).
    pub arm: [f32; ARM_DIMS],
    /// +1 open, -1 close.
    pub gripper: f32,
    pub gripper_prob: f32,
    /// Things the caller should know (truncated instruction, camera that sees nothing).
    pub warnings: Vec<String>,
    /// Wall-clock time of the step.
    pub latency_ms: f64,
}

impl Action {
    pub fn as_array(&self) -> [f32; 7] {
        let a = self.arm;
        [a[0], a[1], a[2], a[3], a[4], a[5], self.gripper]
    }
}

/// Decoder + policy head over a media tensor: the language half of a step.
pub struct PolicyCore {
    pub decoder: Decoder,
    pub head: PolicyHead,
    /// `decoder_plans[t - 1]`: the decoder and feature pooling for a prompt of t tokens.
    decoder_plans: Vec<Plan>,
    /// `head_plans[n - 1]` for history n = 1..=window, and `head_plans[window]`: full history
    /// with the oldest entry dropped first.
    head_plans: Vec<Plan>,
    readback: Readback,
    /// Steps since the last reset.
    steps: usize,
    embed: Vec<f32>,
    grip: Vec<f32>,
    out: [f32; 8],
    /// The plans the last step ran.
    last: (usize, usize),
}

pub fn core_specs(cfg: &ModelConfig) -> Result<Vec<TensorSpec>> {
    let (Some(dc), Some(pc)) = (&cfg.decoder, &cfg.policy) else {
        return Err(Error::Config("the configuration lacks the decoder or policy section".into()));
    };
    let mut v = crate::model::decoder::tensor_specs(dc, cfg.vision.width);
    v.extend(crate::model::policy_head::tensor_specs(pc, dc.d_model));
    Ok(v)
}

impl PolicyCore {
    pub fn load(ctx: &GpuContext, loader: &Loader, cfg: &ModelConfig, media: &GpuTensor) -> Result<Self> {
        Self::load_with(ctx, loader, cfg, media, false)
    }

    pub fn load_with(ctx: &GpuContext, loader: &Loader, cfg: &ModelConfig, media: &GpuTensor, timestamps: bool) -> Result<Self> {
        let builder = |ctx| if timestamps { PlanBuilder::new(ctx) } else { PlanBuilder::new(ctx).without_timestamps() };
        let (Some(dc), Some(pc)) = (&cfg.decoder, &cfg.policy) else {
            return Err(Error::Config("the configuration lacks the decoder or policy section".into()));
        };
        let decoder = Decoder::load(ctx, loader, dc, cfg.vision.width, media.rows())?;
        let head = PolicyHead::load(ctx, loader, pc, dc.d_model)?;
        let mut decoder_plans = Vec::with_capacity(MAX_TOKENS);
        for t in 1..=MAX_TOKENS {
            let mut plan = builder(ctx);
            plan.stage("decoder");
            decoder.record(&mut plan, t, media)?;
            plan.stage("head");
            head.record_feature(&mut plan, decoder.hidden(), t)?;
            decoder_plans.push(plan.finish()?);
        }
        let mut head_plans = Vec::with_capacity(pc.window + 1);
        for (n, shift) in (1..=pc.window).map(|n| (n, false)).chain(std::iter::once((pc.window, true))) {
            let mut plan = builder(ctx);
            plan.stage("lstm");
            head.record_step(&mut plan, n, shift)?;
            head_plans.push(plan.finish()?);
        }
        let readback = Readback::new(ctx, "policy.readback", 32)?;
        Ok(Self {
            decoder,
            head,
            decoder_plans,
            head_plans,
            readback,
            steps: 0,
            embed: Vec::new(),
            grip: Vec::new(),
            out: [0.0; 8],
            last: (0, 0),
        })
    }

    /// GPU ms per stage of the last step (plans built with timestamps).
    pub fn stage_gpu_ms(&self, ctx: &GpuContext) -> Result<Vec<(String, f64)>> {
        let mut v = self.decoder_plans[self.last.0].stage_gpu_ms(ctx)?.unwrap_or_default();
        v.extend(self.head_plans[self.last.1].stage_gpu_ms(ctx)?.unwrap_or_default());
        Ok(v)
    }

    pub fn reset(&mut self) {
        self.steps = 0;
    }

    /// Benchmarks: from now on run as if the history were full (the LSTM over `window`
    /// features, the steady state of a long subtask), whatever the history holds.
    pub fn assume_full_history(&mut self) {
        self.steps = self.steps.max(self.head.cfg.window);
    }

    /// Upload the prompt and robot state; returns the plans to run this step.
    fn prepare(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<(usize, usize)> {
        if robot_obs.len() != ROBOT_OBS_LEN {
            return Err(Error::BadInput {
                what: "robot state".into(),
                message: format!("has {} values, expected {ROBOT_OBS_LEN}", robot_obs.len()),
            });
        }
        if let Some(i) = robot_obs.iter().position(|v| !v.is_finite()) {
            return Err(Error::BadInput { what: "robot state".into(), message: format!("value {i} is {}", robot_obs[i]) });
        }
        let t = ids.len();
        if t == 0 || t > MAX_TOKENS {
            return Err(Error::BadInput { what: "prompt".into(), message: format!("{t} tokens (1..={MAX_TOKENS})") });
        }
        self.decoder.embed(ids, &mut self.embed)?;
        ctx.write_at(&self.decoder.x, 0, &self.embed)?;
        ctx.write(&self.head.arm_obs, &robot_obs[..ARM_DIMS])?;
        self.head.gripper_embedding(robot_obs[ROBOT_OBS_LEN - 1], &mut self.grip);
        ctx.write_at(&self.head.state_in, self.decoder.cfg.d_model, &self.grip)?;
        let window = self.head.cfg.window;
        let head = if self.steps >= window { window } else { self.steps };
        Ok((t - 1, head))
    }

    fn encode(&mut self, enc: &mut wgpu::CommandEncoder, plans: (usize, usize)) {
        self.last = plans;
        self.decoder_plans[plans.0].encode(enc);
        self.head_plans[plans.1].encode(enc);
        self.readback.copy_from(enc, &self.head.out.buffer, 0, 32);
    }

    fn finish(&mut self, ctx: &GpuContext) -> Result<(f32, [f32; ARM_DIMS], f32)> {
        self.readback.read_into(ctx, &mut self.out)?;
        self.steps += 1;
        let mut arm = [0f32; ARM_DIMS];
        arm.copy_from_slice(&self.out[..ARM_DIMS]);
        let prob = self.out[ARM_DIMS];
        if arm.iter().chain(std::iter::once(&prob)).any(|v| !v.is_finite()) {
            return Err(Error::NonFinite { name: "action (check the weights and inputs)".into() });
        }
        Ok((if prob > 0.5 { 1.0 } else { -1.0 }, arm, prob))
    }

    /// One step of the language half with `media` already in place (tests, decoder fixtures).
    pub fn step_with_media(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<Action> {
        let start = Instant::now();
        let plans = self.prepare(ctx, ids, robot_obs)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.encode(&mut enc, plans);
        ctx.queue.submit([enc.finish()]);
        let (gripper, arm, gripper_prob) = self.finish(ctx)?;
        Ok(Action { arm, gripper, gripper_prob, warnings: Vec::new(), latency_ms: start.elapsed().as_secs_f64() * 1e3 })
    }
}

/// The whole policy.
pub struct Policy {
    pub ctx: GpuContext,
    pub cfg: ModelConfig,
    pub media: MediaEncoder,
    pub core: PolicyCore,
    media_plan: Plan,
    tokenizer: PromptTokenizer,
    pre: CameraPreprocessor,
    normalized: Vec<f32>,
    /// Milliseconds the load took.
    pub load_ms: f64,
    /// What the load noticed but did not fail on (unused tensors).
    pub load_warnings: Vec<String>,
    pub timings: StepTimings,
}

impl Policy {
    /// Load weights (a `.safetensors` file with its configuration in the metadata) and a
    /// `tokenizer.json`; `tokenizer = None` takes the one embedded in the weight file's metadata.
    pub fn load(weights: &str, tokenizer: Option<&str>, options: &PolicyOptions) -> Result<Self> {
        let file = SafetensorsFile::open(weights)?;
        let mut cfg = file.config()?;
        if let (Some(h), Some(d)) = (options.hidden_layers, cfg.decoder.as_mut()) {
            d.hidden_layers = h;
        }
        let tokenizer = match tokenizer {
            Some(p) => PromptTokenizer::from_file(p)?,
            None => match file.metadata().get("robouniview.tokenizer") {
                Some(json) => PromptTokenizer::from_json(json)?,
                None => return Err(Error::BadInput { what: "tokenizer".into(), message: format!("none given and {weights} embeds none") }),
            },
        };
        Self::from_source(&file, cfg, tokenizer, options)
    }

    /// Build from any weight source (a file, or synthetic weights for benchmarks).
    pub fn from_source(src: &dyn WeightSource, cfg: ModelConfig, tokenizer: PromptTokenizer, options: &PolicyOptions) -> Result<Self> {
        let start = Instant::now();
        cfg.validate()?;
        let Some(dc) = &cfg.decoder else { return Err(Error::Config("the configuration lacks the decoder section".into())) };
        if tokenizer.vocab_size() > dc.vocab {
            return Err(Error::Config(format!(
                "the tokenizer has {} tokens but the decoder's vocabulary is {}",
                tokenizer.vocab_size(),
                dc.vocab
            )));
        }
        let mut specs = crate::model::media::tensor_specs(&cfg)?;
        specs.extend(core_specs(&cfg)?);
        src.validate(&specs)?;
        let ctx = GpuContext::new(&options.gpu)?;
        let load_warnings: Vec<String> = src.extra(&specs).into_iter().map(|n| format!("weight file has an unused tensor `{n}`")).collect();
        let loader = Loader::with_progress(&ctx, src, &specs).with_weight_storage(options.weight_storage);
        let media = MediaEncoder::load(&ctx, &loader, &cfg)?;
        let core = PolicyCore::load_with(&ctx, &loader, &cfg, &media.media, options.timestamps)?;
        let mut plan = if options.timestamps { PlanBuilder::new(&ctx) } else { PlanBuilder::new(&ctx).without_timestamps() };
        media.record(&mut plan)?;
        let media_plan = plan.finish()?;
        let vc = &cfg.vision;
        let pre = CameraPreprocessor::new(2, vc.image_size, vc.mean, vc.std);
        let normalized = vec![0f32; 2 * 3 * vc.image_size * vc.image_size];
        ctx.wait(None)?;
        let load_ms = start.elapsed().as_secs_f64() * 1e3;
        Ok(Self { ctx, cfg, media, core, media_plan, tokenizer, pre, normalized, load_ms, load_warnings, timings: StepTimings::default() })
    }

    /// Start a new subtask: clears the LSTM history.
    pub fn reset(&mut self) {
        self.core.reset();
    }

    /// Benchmarks only: time the steady state (LSTM over a full history) without running
    /// `window` steps first.
    pub fn assume_full_history(&mut self) {
        self.core.assume_full_history();
    }

    /// Steps since the last reset.
    pub fn steps_since_reset(&self) -> usize {
        self.core.steps
    }

    /// Token ids of an instruction's prompt (cached until the instruction changes).
    pub fn tokenize(&mut self, instruction: &str) -> Result<Vec<u32>> {
        Ok(self.tokenizer.encode(instruction)?.ids)
    }

    /// GPU ms per stage of the last step (vit, uvformer, gripper, decoder, head, lstm), when
    /// loaded with `timestamps`.
    pub fn stage_gpu_ms(&self) -> Result<Vec<(String, f64)>> {
        let mut v = self.media_plan.stage_gpu_ms(&self.ctx)?.unwrap_or_default();
        v.extend(self.core.stage_gpu_ms(&self.ctx)?);
        Ok(v)
    }

    pub fn step(&mut self, obs: &Observation) -> Result<Action> {
        let start = Instant::now();
        let mut warnings = Vec::new();
        let cams = [(obs.calib_static, &obs.rgb_static, "static"), (obs.calib_gripper, &obs.rgb_gripper, "gripper")];
        for (cam, img, name) in cams {
            cam.validate(name)?;
            cam.check_image(name, img.width, img.height)?;
        }
        let t0 = Instant::now();
        let enc = self.tokenizer.encode(obs.instruction)?;
        if let Some(n) = enc.truncated_from {
            warnings.push(format!("the instruction's prompt has {n} tokens; truncated to {MAX_TOKENS} as the authors do"));
        }
        let plans = self.core.prepare(&self.ctx, &enc.ids, obs.robot_obs)?;
        let t1 = Instant::now();
        let plane = self.normalized.len() / 2;
        let (a, b) = self.normalized.split_at_mut(plane);
        self.pre.process(0, "static camera image", &obs.rgb_static, a)?;
        self.pre.process(1, "gripper camera image", &obs.rgb_gripper, b)?;
        self.ctx.write(&self.media.vit.images, &self.normalized)?;
        let t2 = Instant::now();
        warnings.extend(self.media.set_cameras(&self.ctx, [obs.calib_static, obs.calib_gripper])?);
        let t3 = Instant::now();
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        self.media_plan.encode(&mut encoder);
        self.core.encode(&mut encoder, plans);
        self.ctx.queue.submit([encoder.finish()]);
        let (gripper, arm, gripper_prob) = self.core.finish(&self.ctx)?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let t4 = Instant::now();
        self.timings = StepTimings { text_ms: ms(t0, t1), preprocess_ms: ms(t1, t2), cameras_ms: ms(t2, t3), gpu_ms: ms(t3, t4) };
        Ok(Action { arm, gripper, gripper_prob, warnings, latency_ms: start.elapsed().as_secs_f64() * 1e3 })
    }
}
