//! The robot-facing runtime: [`Policy::load`] once, [`Policy::step`] every control step,
//! [`Policy::reset`] at the start of each subtask. One policy serves several robots when loaded
//! with [`PolicyOptions::max_robots`]: [`Policy::step_robot`], [`Policy::reset_robot`] and
//! [`Policy::step_batch`] keep one LSTM history per robot.
//!
//! Everything GPU-side is built at load: weights, activation buffers, and the dispatch plans
//! (one per prompt length 1..=32 for the decoder, one per history length for the LSTM head), so
//! a step allocates no GPU buffer (a batch of [`Policy::step_batch`] records its decoder plan,
//! one per robot count and padded prompt length, on first use). A step uploads the images, reference points, prompt
//! embeddings and robot state, records the media, decoder and head plans into one command
//! encoder, submits once and reads back 7 floats and the non-finite guard's flags word (the
//! media, the decoder's hidden state, the LSTM input, its gates and the heads' hidden layers are
//! scanned for NaN and Inf inside the plans, so a broken model is an error, not a finite action).

use std::sync::Arc;
use std::time::Instant;

use crate::camera::Camera;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuOptions, Plan, PlanBuilder, PlanStats};
use crate::model::config::{CamerasConfig, FullConfig, ModelConfig};
use crate::model::decoder::HiddenLayers;
use crate::model::language::{PolicyCore, MEDIA_FLAG};
use crate::model::loader::{self, Loader};
use crate::model::media::MediaEncoder;
use crate::model::occupancy::{self, Occupancy, OccupancyConfig, OccupancyHead};
use crate::model::policy_head::ARM_DIMS;
pub use crate::model::policy_head::ROBOT_OBS_LEN;
use crate::model::probe::{Probe, Stepwise};
use crate::model::WeightStorage;
use crate::ops;
use crate::preprocess::{CameraPreprocessor, RgbImage};
use crate::tokenizer::PromptTokenizer;
use crate::weights::{SafetensorsFile, TensorSpec, WeightSource};

/// Relative tolerance of float outputs with f16 weights (a weight file in f16, or any weights
/// stored as f16 on the GPU): half precision keeps 11 significant bits (rounding 2^-11 = 4.9e-4
/// per weight); through the 4-layer LSTM and its 12-step re-run that grows to the 2e-2 measured
/// on `lstm_out` of the tiny episode, so 5e-2 passes f16 rounding and still fails a wrong tensor
/// (errors of order 1). Token ids and gripper decisions stay exact.
pub const F16_REL_TOL: f64 = 5e-2;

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
    /// Robot slots, each with its own LSTM history (0 or 1: one robot). With more than one,
    /// each slot costs a `[window, d]` f32 buffer (12 x 2048 x 4 = 96 KiB in the paper model).
    pub max_robots: usize,
    /// Robots one [`Policy::step_batch`] submission runs together (0 or 1: one at a time, as
    /// [`Policy::step_robot`]; at most `max_robots`). With more, the ViT's activations are sized
    /// for `2 * max_batch` images, the decoder's for `max_batch` prompts of 32 tokens and its
    /// cross-attention keys for `max_batch` media, each robot gets an input slot (its two images,
    /// reference points and state) and a second `[window, d]` history buffer.
    pub max_batch: usize,
}

/// A robot slot of a policy loaded with [`PolicyOptions::max_robots`]: 0..max_robots.
pub type RobotId = usize;

/// Most robot slots a policy may be loaded with.
pub const MAX_ROBOTS: usize = 1024;

/// Where a load's time went, in order ([`Policy::load_stats`]; `robouniview bench` prints it).
/// On lavapipe nearly all of it is compiling kernels: `record_ms` (each pipeline is compiled
/// when a plan first needs it; `compile_ms` is their sum over the threads that record side by
/// side) and `warm_up_ms` (lavapipe compiles a pipeline to machine code at its first dispatch,
/// which the load's warm-up makes happen before the first step). docs/cold-start.md.
#[derive(Debug, Clone, Default)]
pub struct LoadStats {
    /// Reading and checking the weight file's configuration and tensors.
    pub check_ms: f64,
    /// Instance, adapter and device (0 when the process's shared device already existed).
    pub device_ms: f64,
    /// Converting and uploading the weights.
    pub weights_ms: f64,
    /// Recording the plans, compiling the pipelines they need.
    pub record_ms: f64,
    /// Pipelines this load compiled (those the device already had are shared) and their compile
    /// time summed over threads.
    pub pipelines_compiled: usize,
    pub compile_ms: f64,
    /// The device's slowest compiles so far: (kernel and constants, ms).
    pub slowest_pipelines: Vec<(String, f64)>,
    /// One workgroup of every distinct pipeline, run once.
    pub warm_up_ms: f64,
    pub warm_up_pipelines: usize,
    /// The on-disk pipeline cache file, when the adapter offers one, and whether it was read.
    pub pipeline_cache: Option<String>,
    pub pipeline_cache_hit: bool,
    pub total_ms: f64,
}

impl LoadStats {
    /// One line: the split and the counts.
    pub fn summary(&self) -> String {
        format!(
            "load {:.0} ms: check {:.0}, device {:.0}, weights {:.0}, plans {:.0} ({} pipelines compiled, {:.0} ms over threads), warm-up {:.0} ({} pipelines); pipeline cache {}",
            self.total_ms,
            self.check_ms,
            self.device_ms,
            self.weights_ms,
            self.record_ms,
            self.pipelines_compiled,
            self.compile_ms,
            self.warm_up_ms,
            self.warm_up_pipelines,
            match (&self.pipeline_cache, self.pipeline_cache_hit) {
                (None, _) => "none".to_string(),
                (Some(p), true) => format!("{p} (read)"),
                (Some(p), false) => format!("{p} (new)"),
            }
        )
    }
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
    /// Wall-clock time of the step; of a batched step, from [`Policy::step_batch`]'s start to its
    /// submission's readback (the robots of one submission share it).
    pub latency_ms: f64,
}

impl Action {
    pub fn as_array(&self) -> [f32; 7] {
        let a = self.arm;
        [a[0], a[1], a[2], a[3], a[4], a[5], self.gripper]
    }
}

/// A batch entry whose inputs are in their slot, waiting for the batch's submission.
struct Staged {
    /// Its place in the caller's list.
    index: usize,
    robot: RobotId,
    ids: Vec<u32>,
    warnings: Vec<String>,
}

/// The whole policy.
pub struct Policy {
    ctx: Arc<GpuContext>,
    /// The file's configuration (with [`PolicyOptions::hidden_layers`] applied).
    cfg: ModelConfig,
    /// The image sizes the calibrations must be for (`cameras`, the validity test's W x H).
    cameras: CamerasConfig,
    media: MediaEncoder,
    core: PolicyCore,
    media_plan: Plan,
    /// Batches (loaded with `max_batch` > 1): entry n-1 runs the ViT over n robots' cameras.
    vit_batch_plans: Vec<Plan>,
    /// Batches: entry b runs the rest of the vision half of batch slot b (its ViT tokens in,
    /// the media out) and the guard over the media.
    after_vit_plans: Vec<Plan>,
    tokenizer: PromptTokenizer,
    pre: CameraPreprocessor,
    load_stats: LoadStats,
    load_warnings: Vec<String>,
    timings: StepTimings,
    occupancy: Option<OccupancyHead>,
    /// A step has run since the load (the unified view holds something).
    stepped: bool,
    /// What the last step's (or batch's) submission recorded.
    step_stats: PlanStats,
}

/// What [`check_weights`] found in a weight file that passed: how many tensors the policy reads,
/// and the warnings [`Policy::load`] would give (unused tensors, tokenizer settings switched off).
#[derive(Debug, Clone, PartialEq)]
pub struct WeightCheck {
    pub tensors: usize,
    pub warnings: Vec<String>,
}

/// Everything [`Policy::load`] checks before it opens a device, without one: the file opens,
/// its configuration parses and is within bounds, every tensor the policy reads is present, of
/// the right shape and dtype and finite, and the tokenizer (`tokenizer`, or the one the file
/// embeds) fits the vocabulary. A file this accepts loads unless the adapter cannot hold it.
pub fn check_weights(weights: &str, tokenizer: Option<&str>) -> Result<WeightCheck> {
    check_weights_file(&SafetensorsFile::open(weights)?, tokenizer)
}

/// [`check_weights`] of an open file.
pub fn check_weights_file(file: &SafetensorsFile, tokenizer: Option<&str>) -> Result<WeightCheck> {
    let cfg = ModelConfig::from_file(file)?;
    let tokenizer = tokenizer_for(file, tokenizer)?;
    let checked = Checked::new(file, cfg, &tokenizer, &PolicyOptions::default())?;
    Ok(WeightCheck { tensors: checked.specs.len(), warnings: checked.warnings })
}

/// The tokenizer at `path`, or the one `file` embeds in its metadata.
fn tokenizer_for(file: &SafetensorsFile, path: Option<&str>) -> Result<PromptTokenizer> {
    match path {
        Some(p) => PromptTokenizer::from_file(p),
        None => match file.metadata().get("robouniview.tokenizer") {
            Some(json) => PromptTokenizer::from_json(json),
            None => Err(Error::BadInput { what: "tokenizer".into(), message: format!("none given and {} embeds none", file.path()) }),
        },
    }
}

/// A configuration and weight source that passed every check a load makes before the device.
struct Checked {
    cfg: ModelConfig,
    full: FullConfig,
    specs: Vec<TensorSpec>,
    warnings: Vec<String>,
}

impl Checked {
    fn new(src: &dyn WeightSource, mut cfg: ModelConfig, tokenizer: &PromptTokenizer, options: &PolicyOptions) -> Result<Self> {
        if let (Some(h), Some(d)) = (options.hidden_layers, cfg.decoder.as_mut()) {
            d.hidden_layers = h;
        }
        cfg.validate()?;
        let full: FullConfig = cfg.full()?;
        let vocab = full.language.decoder.vocab;
        if tokenizer.vocab_size() > vocab {
            return Err(Error::Config(format!(
                "the tokenizer has {} tokens but the decoder's vocabulary is {vocab}",
                tokenizer.vocab_size()
            )));
        }
        // Every tensor the load code reads (a dry run), validated as a whole before the GPU opens.
        let specs = loader::expected(&full)?;
        let unused = crate::model::unused(src, &specs, |n| full.language.decoder.skips(n));
        if let Err(e) = src.validate(&specs) {
            // A misspelt or swapped name shows up as missing there and as unused here.
            if unused.is_empty() {
                return Err(e);
            }
            let mut errors = match e {
                Error::Many(v) => v,
                other => vec![other],
            };
            errors.extend(unused.iter().map(|n| Error::Format {
                path: src.describe(),
                message: format!("holds tensor `{n}`, which no stage reads (a misspelt name?)"),
            }));
            return Err(Error::Many(errors));
        }
        let mut warnings: Vec<String> = tokenizer.load_warnings().to_vec();
        warnings.extend(unused.into_iter().map(|n| format!("weight file has an unused tensor `{n}`")));
        Ok(Self { cfg, full, specs, warnings })
    }
}

impl Policy {
    /// Load weights (a `.safetensors` file with its configuration in the metadata) and a
    /// `tokenizer.json`; `tokenizer = None` takes the one embedded in the weight file's metadata.
    pub fn load(weights: &str, tokenizer: Option<&str>, options: &PolicyOptions) -> Result<Self> {
        let file = SafetensorsFile::open(weights)?;
        let cfg = ModelConfig::from_file(&file)?;
        let tokenizer = tokenizer_for(&file, tokenizer)?;
        let grid = cfg.uvformer.as_ref().map(|u| u.grid_config());
        let mut policy = Self::from_source(&file, cfg, tokenizer, options)?;
        // The occupancy decoder of the pre-training, when the file carries it (docs/occupancy.md).
        if let Some(grid) = grid {
            if let Some(occ) = OccupancyConfig::from_file(&file, &grid)? {
                policy.attach_occupancy(&file, &occ)?;
            }
        }
        Ok(policy)
    }

    /// Load the occupancy decoder from `src` (the policy's own file, or another one holding the
    /// decoder's tensors under the authors' names); [`Policy::occupancy`] then runs it.
    pub fn attach_occupancy(&mut self, src: &dyn WeightSource, cfg: &OccupancyConfig) -> Result<()> {
        let names: Vec<String> = occupancy::tensor_specs(cfg)?.into_iter().map(|s| format!("`{}`", s.name)).collect();
        self.load_warnings.retain(|w| !names.iter().any(|n| w.ends_with(n.as_str())));
        self.occupancy = Some(OccupancyHead::load(&self.ctx, src, cfg)?);
        Ok(())
    }

    /// The occupancy decoder's prediction from the last step's unified view, on demand (off the
    /// control step's path); `None` when no decoder is loaded.
    pub fn occupancy(&self) -> Result<Option<Occupancy>> {
        let Some(head) = &self.occupancy else { return Ok(None) };
        if !self.stepped {
            return Err(Error::BadInput {
                what: "occupancy".into(),
                message: "needs a step first: it decodes the last step's unified view".into(),
            });
        }
        head.run(&self.ctx, self.media.unified_view()).map(Some)
    }

    /// Build from any weight source (a file, or synthetic weights for benchmarks).
    pub fn from_source(src: &dyn WeightSource, cfg: ModelConfig, tokenizer: PromptTokenizer, options: &PolicyOptions) -> Result<Self> {
        Self::build(None, src, cfg, tokenizer, options)
    }

    /// [`Policy::from_source`] on a device that already exists (`options.gpu` is not used):
    /// several policies share one GPU, and each reuses the kernels compiled for the others.
    pub fn from_source_on(
        ctx: Arc<GpuContext>,
        src: &dyn WeightSource,
        cfg: ModelConfig,
        tokenizer: PromptTokenizer,
        options: &PolicyOptions,
    ) -> Result<Self> {
        Self::build(Some(ctx), src, cfg, tokenizer, options)
    }

    /// [`Policy::load`] of an open weight file on a device that already exists.
    pub fn load_file_on(ctx: Arc<GpuContext>, file: &SafetensorsFile, tokenizer: Option<&str>, options: &PolicyOptions) -> Result<Self> {
        let cfg = ModelConfig::from_file(file)?;
        let tokenizer = tokenizer_for(file, tokenizer)?;
        Self::build(Some(ctx), file, cfg, tokenizer, options)
    }

    fn build(
        ctx: Option<Arc<GpuContext>>,
        src: &dyn WeightSource,
        cfg: ModelConfig,
        tokenizer: PromptTokenizer,
        options: &PolicyOptions,
    ) -> Result<Self> {
        let start = Instant::now();
        if options.max_robots > MAX_ROBOTS {
            return Err(Error::BadInput { what: "max_robots".into(), message: format!("is {}, at most {MAX_ROBOTS}", options.max_robots) });
        }
        let Checked { cfg, full, specs, warnings: load_warnings } = Checked::new(src, cfg, &tokenizer, options)?;
        let checked = Instant::now();
        let ctx = match ctx {
            Some(c) => c,
            None if options.gpu.own_device => Arc::new(GpuContext::new(&options.gpu)?),
            None => GpuContext::shared(&options.gpu)?,
        };
        let compiled_before = ctx.pipeline_stats();
        let device_ready = Instant::now();
        let w = Loader::new(&ctx, src, options.weight_storage, &specs).with_progress().load(&full)?;
        let uploaded = Instant::now();
        if options.max_batch > MAX_ROBOTS {
            return Err(Error::BadInput { what: "max_batch".into(), message: format!("is {}, at most {MAX_ROBOTS}", options.max_batch) });
        }
        let batch = if options.max_robots > 1 { options.max_batch.clamp(1, options.max_robots) } else { 1 };
        let media = MediaEncoder::with_slots(&ctx, w.media, &full.media, batch)?;
        let core = PolicyCore::new(&ctx, w.language, &full.language, media.media(), options.timestamps, options.max_robots, batch)?;
        let mut plan = if options.timestamps { PlanBuilder::new(&ctx) } else { PlanBuilder::new(&ctx).without_timestamps() };
        media.record(&mut plan)?;
        ops::check_finite(&mut plan, media.media(), 0, media.media().numel(), MEDIA_FLAG, core.flags())?;
        let media_plan = plan.finish()?;
        let (mut vit_batch_plans, mut after_vit_plans) = (Vec::new(), Vec::new());
        if batch > 1 {
            for n in 1..=batch {
                let mut plan = PlanBuilder::new(&ctx).without_timestamps();
                media.record_vit_batch(&mut plan, n)?;
                vit_batch_plans.push(plan.finish()?);
                let mut plan = PlanBuilder::new(&ctx).without_timestamps();
                media.record_after_vit(&mut plan, n - 1)?;
                ops::check_finite(&mut plan, media.media(), 0, media.media().numel(), MEDIA_FLAG, core.flags())?;
                after_vit_plans.push(plan.finish()?);
            }
        }
        let pre = cfg.vision.preprocessor(2);
        ctx.wait(None)?;
        let recorded = Instant::now();
        let warmed =
            crate::gpu::warm_up(&ctx, std::iter::once(&media_plan).chain(&vit_batch_plans).chain(&after_vit_plans).chain(core.plans()))?;
        ctx.save_pipeline_cache();
        let done = Instant::now();
        let load_ms = (done - start).as_secs_f64() * 1e3;
        let compiled = ctx.pipeline_stats();
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let load_stats = LoadStats {
            check_ms: ms(start, checked),
            device_ms: ms(checked, device_ready),
            weights_ms: ms(device_ready, uploaded),
            record_ms: ms(uploaded, recorded),
            pipelines_compiled: compiled.compiled - compiled_before.compiled,
            compile_ms: compiled.compile_ms - compiled_before.compile_ms,
            slowest_pipelines: compiled.slowest.clone(),
            warm_up_ms: ms(recorded, done),
            warm_up_pipelines: warmed,
            pipeline_cache: ctx.pipeline_cache_path().map(|p| p.display().to_string()),
            pipeline_cache_hit: compiled.cache_hit,
            total_ms: load_ms,
        };
        log::info!("{}", load_stats.summary());
        let cameras = cfg.cameras.clone().unwrap_or_default();
        Ok(Self {
            ctx,
            cfg,
            cameras,
            media,
            core,
            media_plan,
            vit_batch_plans,
            after_vit_plans,
            tokenizer,
            pre,
            load_stats,
            load_warnings,
            timings: StepTimings::default(),
            occupancy: None,
            stepped: false,
            step_stats: PlanStats::default(),
        })
    }

    /// The configuration the policy runs (the file's, with the options applied).
    pub fn config(&self) -> &ModelConfig {
        &self.cfg
    }

    /// The GPU the policy runs on (adapter, buffer counts).
    pub fn gpu(&self) -> &GpuContext {
        &self.ctx
    }

    /// Tests only (fault injection): destroy the device, as a driver reset would; the next step
    /// fails with [`Error::DeviceLost`]. Every policy on the same device (see
    /// [`GpuContext::shared`]) loses it; later loads get a new one.
    #[doc(hidden)]
    pub fn lose_device_for_tests(&self) {
        self.ctx.device.destroy();
    }

    /// The adapter in words: name, backend, type, driver.
    pub fn adapter_info(&self) -> String {
        self.ctx.describe()
    }

    /// Milliseconds the load took.
    pub fn load_ms(&self) -> f64 {
        self.load_stats.total_ms
    }

    /// Where the load's time went (see [`LoadStats`]).
    pub fn load_stats(&self) -> &LoadStats {
        &self.load_stats
    }

    /// What the load noticed but did not fail on (unused tensors, tokenizer settings switched off).
    pub fn load_warnings(&self) -> &[String] {
        &self.load_warnings
    }

    /// Host-side time of the last step's parts.
    pub fn timings(&self) -> &StepTimings {
        &self.timings
    }

    /// An intermediate tensor of the last step (verification; see [`Probe`]).
    pub fn probe(&self, probe: Probe) -> Result<Vec<f32>> {
        if probe.is_language() {
            self.core.probe(&self.ctx, probe)
        } else {
            self.media.probe(&self.ctx, probe)
        }
    }

    /// Start a new subtask: clears the LSTM history (robot 0's, the one [`Policy::step`] runs).
    pub fn reset(&mut self) {
        // Robot 0 is always a slot.
        let _ = self.core.reset_robot(0);
    }

    /// Robot slots, chosen at load ([`PolicyOptions::max_robots`], at least 1).
    pub fn max_robots(&self) -> usize {
        self.core.robots()
    }

    /// Robots one [`Policy::step_batch`] submission runs together, chosen at load
    /// ([`PolicyOptions::max_batch`], at least 1, at most the robot slots).
    pub fn max_batch(&self) -> usize {
        self.core.max_batch()
    }

    /// Start a new subtask for `robot`: clears its LSTM history only.
    pub fn reset_robot(&mut self, robot: RobotId) -> Result<()> {
        self.core.reset_robot(robot)
    }

    /// `robot`'s steps since its last reset (0 for an id that is not a slot).
    pub fn robot_steps(&self, robot: RobotId) -> usize {
        self.core.robot_steps(robot)
    }

    /// Benchmarks only ([`crate::internals::bench::assume_full_history`]).
    pub(crate) fn assume_full_history(&mut self) {
        self.core.assume_full_history();
    }

    /// Steps since the last reset (robot 0's).
    pub fn steps_since_reset(&self) -> usize {
        self.core.robot_steps(0)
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

    /// The compute dispatches, compute passes and buffer copies the last step's submission
    /// recorded, per stage (vit, uvformer, gripper, decoder, head, lstm) and in all
    /// ([`PlanStats::total`]); after [`Policy::step_batch`], those of its last submission.
    /// Empty before the first step.
    pub fn step_stats(&self) -> PlanStats {
        let mut stats = self.step_stats.clone();
        stats.stages.retain(|s| (s.dispatches, s.passes, s.copies) != (0, 0, 0));
        stats
    }

    /// One control step. Every input is checked before anything is written (calibrations, image
    /// sizes against the calibrations and the model's `cameras`, robot state, instruction), and a
    /// step whose internals go NaN or infinite is an [`Error::NonFiniteStep`] naming the first
    /// such stage. A step that fails leaves the history as it was. This is robot 0's step.
    pub fn step(&mut self, obs: &Observation) -> Result<Action> {
        self.step_robot(0, obs)
    }

    /// Several robots' steps, in the order given: one result per entry, so one robot's bad input
    /// (or an id that is not a slot) is that robot's error only. A robot listed twice steps twice.
    ///
    /// On a policy loaded with [`PolicyOptions::max_batch`] > 1, up to that many distinct robots
    /// run as one command-buffer submission with one readback: each robot's inputs are checked
    /// and uploaded to its own slot, the ViT runs once over all robots' camera images (2 per
    /// robot: its matmuls over every image's rows, its attention batched per image), the rest
    /// of the vision half (UVFormer, PETR, perceiver) runs per robot on its images' ViT tokens
    /// into the robot's media slot, the decoder runs once over
    /// every robot's prompt (right-padded to the longest; each prompt's rows are unchanged by
    /// the padding, docs/model.md §6) with its matmuls over all robots' rows, and the pooling and
    /// LSTM head run per robot over its real rows and its own history. Matmuls over more rows may
    /// sum in another order, so an action agrees with the robot's step alone to about 1e-5
    /// relative rather than bit for bit. A robot whose internals go non-finite gets its
    /// [`Error::NonFiniteStep`] (its own flags word) and keeps its history; the others step.
    /// A longer list, or a robot listed again, runs in further submissions, in order. Afterwards
    /// [`Policy::occupancy`] decodes the unified view of the last submission's first robot.
    ///
    /// With `max_batch` 1 the robots run one after another ([`Policy::step_robot`] each: its own
    /// submit and readback), bit-identical to stepping alone.
    pub fn step_batch(&mut self, batch: &[(RobotId, Observation)]) -> Vec<Result<Action>> {
        let size = self.core.max_batch();
        if size <= 1 {
            return batch.iter().map(|(robot, obs)| self.step_robot(*robot, obs)).collect();
        }
        let mut results: Vec<Option<Result<Action>>> = batch.iter().map(|_| None).collect();
        let mut staged: Vec<Staged> = Vec::with_capacity(size);
        let start = Instant::now();
        for (index, (robot, obs)) in batch.iter().enumerate() {
            if staged.len() == size || staged.iter().any(|s| s.robot == *robot) {
                self.run_staged(&mut staged, &mut results, start);
            }
            match self.stage(staged.len(), *robot, obs) {
                Ok((ids, warnings)) => staged.push(Staged { index, robot: *robot, ids, warnings }),
                Err(e) => results[index] = Some(Err(e)),
            }
        }
        self.run_staged(&mut staged, &mut results, start);
        results.into_iter().map(|r| r.unwrap_or_else(|| Err(Error::Gpu("a batch entry was not run".into())))).collect()
    }

    /// Check one batch entry and upload its inputs to batch slot `slot`; returns its prompt and
    /// warnings. A robot that fails here has written nothing the batch reads.
    fn stage(&mut self, slot: usize, robot: RobotId, obs: &Observation) -> Result<(Vec<u32>, Vec<String>)> {
        self.check_cameras(obs)?;
        let enc = self.tokenizer.encode(obs.instruction)?;
        self.core.check_entry(robot, &enc.ids, obs.robot_obs)?;
        let mut warnings = enc.warnings();
        let normalized = self.pre.prepare(&[("static camera image", &obs.rgb_static), ("gripper camera image", &obs.rgb_gripper)])?;
        warnings.extend(self.media.write_slot(&self.ctx, slot, normalized, [obs.calib_static, obs.calib_gripper])?);
        self.core.write_state_slot(&self.ctx, slot, obs.robot_obs)?;
        Ok((enc.ids, warnings))
    }

    /// Run the staged robots as one submission (the ViT over all robots' cameras, the rest of
    /// the vision half per robot, the decoder over all, the heads per robot) and fill their
    /// results; empties `staged`.
    fn run_staged(&mut self, staged: &mut Vec<Staged>, results: &mut [Option<Result<Action>>], start: Instant) {
        if staged.is_empty() {
            return;
        }
        let t0 = Instant::now();
        let mut enc = self.ctx.device.create_command_encoder(&Default::default());
        let stats = &mut self.step_stats;
        stats.clear();
        for slot in 0..staged.len() {
            stats.other_copies += self.media.load_slot_images(&mut enc, slot);
        }
        if let Some(plan) = self.vit_batch_plans.get(staged.len() - 1) {
            plan.encode_counted(&mut enc, stats);
        }
        // The first robot last: the unified view left for `occupancy` is its.
        for slot in (0..staged.len()).rev() {
            stats.other_copies += self.media.load_slot_cameras(&mut enc, slot);
            self.core.clear_flags(&mut enc);
            if let Some(plan) = self.after_vit_plans.get(slot) {
                plan.encode_counted(&mut enc, stats);
            }
            stats.other_copies += self.core.save_media_slot(&mut enc, slot, self.media.media());
        }
        let entries: Vec<(usize, &[u32])> = staged.iter().map(|s| (s.robot, s.ids.as_slice())).collect();
        let outs = self.core.step_batch(&self.ctx, enc, &entries, stats);
        self.stepped = true;
        let gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        self.timings = StepTimings { gpu_ms, ..Default::default() };
        let latency_ms = start.elapsed().as_secs_f64() * 1e3;
        match outs {
            Ok(outs) => {
                for (s, out) in staged.drain(..).zip(outs) {
                    results[s.index] = Some(out.map(|o| Action {
                        arm: o.arm,
                        gripper: o.gripper,
                        gripper_prob: o.gripper_prob,
                        warnings: s.warnings,
                        latency_ms,
                    }));
                }
            }
            Err(e) => {
                let message = e.to_string();
                let mut first = Some(e);
                for s in staged.drain(..) {
                    // The batch's error for its first robot, the same in words for the others.
                    let e = first.take().unwrap_or_else(|| Error::Gpu(format!("the batch this robot ran in failed: {message}")));
                    results[s.index] = Some(Err(e));
                }
            }
        }
    }

    /// The calibrations and image sizes of an observation, against each other and the model's
    /// `cameras`.
    fn check_cameras(&self, obs: &Observation) -> Result<()> {
        let cams = [(obs.calib_static, &obs.rgb_static, "static"), (obs.calib_gripper, &obs.rgb_gripper, "gripper")];
        for (cam, img, name) in cams {
            cam.validate(name)?;
            cam.check_image(name, img.width, img.height)?;
            let want = self.cameras.size(name);
            if (cam.width, cam.height) != (want.width, want.height) {
                return Err(Error::BadInput {
                    what: format!("{name} camera"),
                    message: format!(
                        "the image and its calibration are {}x{}, but the model's camera `cameras.{name}` is {}x{}: the reference points' \
                         validity test uses the model's size, as the authors do (docs/weights.md)",
                        cam.width, cam.height, want.width, want.height
                    ),
                });
            }
        }
        Ok(())
    }

    /// One control step of `robot` ([`Policy::step`]'s checks and errors, and an error naming
    /// the robot for an id that is not a slot): reads and extends that robot's history only.
    pub fn step_robot(&mut self, robot: RobotId, obs: &Observation) -> Result<Action> {
        let start = Instant::now();
        self.core.check_robot(robot)?;
        self.check_cameras(obs)?;
        let t0 = Instant::now();
        let enc = self.tokenizer.encode(obs.instruction)?;
        // Before `prepare`, which picks the head plan from the robot's history length.
        self.core.select_robot(&self.ctx, robot)?;
        let mut warnings = enc.warnings();
        let plans = self.core.prepare(&self.ctx, &enc.ids, obs.robot_obs)?;
        let t1 = Instant::now();
        let normalized = self.pre.prepare(&[("static camera image", &obs.rgb_static), ("gripper camera image", &obs.rgb_gripper)])?;
        self.media.write_images(&self.ctx, normalized)?;
        let t2 = Instant::now();
        warnings.extend(self.media.set_cameras(&self.ctx, [obs.calib_static, obs.calib_gripper])?);
        let t3 = Instant::now();
        let mut encoder = self.ctx.device.create_command_encoder(&Default::default());
        self.core.clear_flags(&mut encoder);
        self.step_stats.clear();
        self.media_plan.encode_counted(&mut encoder, &mut self.step_stats);
        self.core.encode(&mut encoder, plans, &mut self.step_stats);
        self.ctx.queue.submit([encoder.finish()]);
        self.stepped = true;
        let out = self.core.finish(&self.ctx)?;
        let ms = |a: Instant, b: Instant| (b - a).as_secs_f64() * 1e3;
        let t4 = Instant::now();
        self.timings = StepTimings { text_ms: ms(t0, t1), preprocess_ms: ms(t1, t2), cameras_ms: ms(t2, t3), gpu_ms: ms(t3, t4) };
        Ok(Action {
            arm: out.arm,
            gripper: out.gripper,
            gripper_prob: out.gripper_prob,
            warnings,
            latency_ms: start.elapsed().as_secs_f64() * 1e3,
        })
    }
}
