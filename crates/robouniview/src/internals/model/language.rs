//! The language half of a control step: the decoder over the prompt and the media, the policy
//! head's pooling, state embedding, LSTM history and action heads. Plans are recorded at load,
//! one per prompt length 1..=32 for the decoder and one per history length for the head; for
//! batches, the decoder's plan per (robots, padded prompt length) on first use.

use super::config::LanguageConfig;
use std::collections::HashMap;

use super::decoder::{self, Decoder, MAX_TOKENS};
use super::loader::{Gpu, HasWeights, Kind, Loader, Scope};
use super::policy_head::{self, PolicyHead, ARM_DIMS};
use super::probe::Probe;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, Plan, PlanBuilder, PlanStats, Readback};
use crate::ops::{self, WeightStorage};
use crate::weights::WeightSource;

pub(crate) struct Weights<K: Kind> {
    decoder: decoder::Weights<K>,
    head: policy_head::Weights<K>,
}

impl HasWeights for LanguageConfig {
    type Weights<K: Kind> = Weights<K>;
    fn weights<K: Kind>(&self, vb: &Scope<K>) -> Result<Weights<K>> {
        Ok(Weights {
            decoder: decoder::weights(vb, &self.decoder, self.media_width)?,
            head: policy_head::weights(vb, &self.policy, self.decoder.d_model)?,
        })
    }
}

/// What the head computed in one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeadOutput {
    /// Relative end-effector action in [-1, 1] (tanh).
    pub arm: [f32; ARM_DIMS],
    /// +1 open, -1 close (`gripper_prob > 0.5`).
    pub gripper: f32,
    pub gripper_prob: f32,
}

impl HeadOutput {
    pub fn as_array(&self) -> [f32; 7] {
        let a = self.arm;
        [a[0], a[1], a[2], a[3], a[4], a[5], self.gripper]
    }
}

/// The stages the non-finite guard scans, in pipeline order, with their bits in the step's flags
/// word: a step whose flags are not zero is an error naming the first stage that went non-finite.
/// The media are scanned by the vision half's plan ([`MEDIA_FLAG`]), the others here.
pub const GUARDED_STAGES: [(u32, &str); 5] = [
    (MEDIA_FLAG, "media (the vision half's output)"),
    (HIDDEN_FLAG, "decoder hidden state"),
    (FEATURE_FLAG, "LSTM input (pooled hidden state plus robot-state embedding)"),
    (LSTM_FLAG, "LSTM gates"),
    (HEADS_FLAG, "action heads' hidden layers"),
];
pub const MEDIA_FLAG: u32 = 1;
pub const HIDDEN_FLAG: u32 = 2;
pub const FEATURE_FLAG: u32 = 4;
pub const LSTM_FLAG: u32 = 8;
pub const HEADS_FLAG: u32 = 16;

/// The error for a step whose flags word is `flags` (not zero).
fn non_finite(flags: u32) -> Error {
    let mut set = GUARDED_STAGES.iter().filter(|(bit, _)| flags & bit != 0).map(|(_, name)| name.to_string());
    let stage = set.next().unwrap_or_else(|| format!("flags {flags:#x}"));
    Error::NonFiniteStep { stage, later: set.collect() }
}

/// What a step reads back for one robot: the head's output buffer (6 arm values, the gripper
/// probability, one unused float), then the non-finite guard's flags word. The copies into the
/// readback buffer and the reads out of it use its offsets, not literals.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
struct StepReadback {
    head: [f32; HEAD_OUTPUT_FLOATS],
    flags: u32,
}

use policy_head::OUTPUT_FLOATS as HEAD_OUTPUT_FLOATS;
const HEAD_BYTES: u64 = std::mem::size_of::<[f32; HEAD_OUTPUT_FLOATS]>() as u64;
const FLAGS_OFFSET: u64 = std::mem::offset_of!(StepReadback, flags) as u64;
const FLAGS_BYTES: u64 = std::mem::size_of::<u32>() as u64;
const READBACK_BYTES: u64 = std::mem::size_of::<StepReadback>() as u64;

/// The readback's records as the f32 slice `Readback::read_into` fills.
fn as_floats(r: &mut [StepReadback]) -> &mut [f32] {
    bytemuck::cast_slice_mut(r)
}

/// The action in a head's readback, or the error for a step whose internals or action are not
/// finite.
fn head_output(out: &StepReadback) -> Result<HeadOutput> {
    if out.flags != 0 {
        return Err(non_finite(out.flags));
    }
    let mut arm = [0f32; ARM_DIMS];
    arm.copy_from_slice(&out.head[..ARM_DIMS]);
    let prob = out.head[ARM_DIMS];
    if arm.iter().chain(std::iter::once(&prob)).any(|v| !v.is_finite()) {
        return Err(Error::NonFiniteStep { stage: "action".into(), later: Vec::new() });
    }
    Ok(HeadOutput { arm, gripper: if prob > 0.5 { 1.0 } else { -1.0 }, gripper_prob: prob })
}

/// A robot's LSTM state while another robot's is in the head's history buffers: its step count
/// since its reset and, when it has stepped, a copy of its history (`[window, 4 * lstm_hidden]`) in
/// `history[parked]`. A policy loaded for batches has two buffers per robot: a batch writes a
/// shifted history into the other one, so a robot whose step fails keeps the one it read.
struct ParkedRobot {
    steps: usize,
    history: Vec<GpuTensor>,
    parked: usize,
}

/// What a policy loaded for batches of more than one robot adds ([`PolicyCore::step_batch`]).
struct Batched {
    /// Robots per batch at most.
    size: usize,
    /// Per robot of a batch: its media `[size * media_rows, width]`, copied in after the
    /// robot's UVFormer and perceiver, and the guard's flags after them `[size]`.
    media: GpuTensor,
    flags: GpuTensor,
    /// One robot's rows of the batch's hidden state `[32, d]`, for its pooling.
    rows: GpuTensor,
    /// `feature_plans[t - 1]`: the guard over `rows` and the feature pooling for t tokens.
    feature_plans: Vec<Plan>,
    /// The decoder over (robots, padded prompt length), recorded on first use.
    decoder_plans: HashMap<(usize, usize), Plan>,
    /// Per robot: the head's output (8 floats) then its flags word.
    readback: Readback,
    out: Vec<StepReadback>,
}

/// Decoder + policy head over a media tensor: the language half of a step.
///
/// The head's history buffers hold one robot's history at a time (the active robot's); the
/// other robots' histories are parked in buffers of their own, allocated at load, and swapped in
/// with GPU buffer copies when another robot steps (`PolicyCore::select_robot`).
pub struct PolicyCore {
    decoder: Decoder,
    head: PolicyHead,
    /// `decoder_plans[t - 1]`: the decoder and feature pooling for a prompt of t tokens.
    decoder_plans: Vec<Plan>,
    /// `head_plans[n - 1]` for history n = 1..=window (history buffer 0), then the two plans of
    /// a full history: `head_plans[window + b]` drops the oldest entry of buffer b and appends
    /// into buffer 1 - b.
    head_plans: Vec<Plan>,
    /// The non-finite guard's flags word (`[1]`, u32 bits), cleared at the start of every step.
    flags: GpuTensor,
    /// The head's output (8 floats) then the flags word.
    readback: Readback,
    /// Steps since the last reset.
    steps: usize,
    /// The history buffer that holds the last `window` features once the history is full.
    current: usize,
    out: StepReadback,
    /// The plans the last step ran.
    last: (usize, usize),
    /// Per robot slot: its parked state (the active robot's entry is stale while it is active).
    robots: Vec<ParkedRobot>,
    /// The robot whose history is in the head's buffers (`steps` and `current` are its); none
    /// after a batch, which leaves every history parked.
    active: Option<usize>,
    /// Present when loaded for batches of more than one robot.
    batch: Option<Batched>,
}

impl PolicyCore {
    /// The language half alone over `media` (`[rows, media_width]`, written by the caller), its
    /// tensors validated in `src` first (the decoder fixture; a policy loads both halves together).
    pub fn load(ctx: &GpuContext, src: &dyn WeightSource, storage: WeightStorage, cfg: &LanguageConfig, media: &GpuTensor) -> Result<Self> {
        let w = Loader::load_validated(ctx, src, storage, cfg)?;
        Self::new(ctx, w, cfg, media, false, 1, 1)
    }

    /// `robots` slots of LSTM history (at least one); with more than one, each gets a parking
    /// buffer of `[window, d]` floats (two when `batch` > 1). `batch`: robots one
    /// [`PolicyCore::step_batch`] runs together (1 without more than one robot slot).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        ctx: &GpuContext,
        w: Weights<Gpu>,
        cfg: &LanguageConfig,
        media: &GpuTensor,
        timestamps: bool,
        robots: usize,
        batch: usize,
    ) -> Result<Self> {
        let robots = robots.max(1);
        let batch = if robots > 1 { batch.clamp(1, robots) } else { 1 };
        let builder = |ctx| if timestamps { PlanBuilder::new(ctx) } else { PlanBuilder::new(ctx).without_timestamps() };
        let (dc, pc) = (&cfg.decoder, &cfg.policy);
        let d = dc.d_model;
        let decoder = Decoder::new(ctx, w.decoder, dc, media.rows(), batch)?;
        let head = PolicyHead::new(ctx, w.head, pc, d, batch)?;
        let flags = ctx.tensor("policy.flags", &[1])?;
        // One plan per prompt length, recorded on two threads: each length's row-vector
        // kernels have a ROWS of their own, and compiling them is most of a load on lavapipe.
        let record_decoder = |t: usize| -> Result<Plan> {
            let mut plan = builder(ctx);
            plan.stage("decoder");
            decoder.record(&mut plan, t, media)?;
            ops::check_finite(&mut plan, decoder.hidden(), 0, t * d, HIDDEN_FLAG, &flags)?;
            plan.stage("head");
            head.record_feature(&mut plan, decoder.hidden(), t)?;
            ops::check_finite(&mut plan, head.feature(), 0, d, FEATURE_FLAG, &flags)?;
            plan.finish()
        };
        let decoder_plans = crate::gpu::in_parallel(MAX_TOKENS, |i| record_decoder(i + 1))?;
        let mut head_plans = Vec::with_capacity(pc.window + 2);
        let steps = (1..=pc.window).map(|n| (n, None)).chain([(pc.window, Some(0)), (pc.window, Some(1))]);
        for (n, shift_from) in steps {
            let mut plan = builder(ctx);
            plan.stage("lstm");
            head.record_step(&mut plan, n, shift_from, (LSTM_FLAG, HEADS_FLAG, &flags))?;
            head_plans.push(plan.finish()?);
        }
        let readback = Readback::new(ctx, "policy.readback", READBACK_BYTES)?;
        let parking = if robots == 1 {
            0
        } else if batch == 1 {
            1
        } else {
            2
        };
        let robots = (0..robots)
            .map(|r| {
                let history = (0..parking)
                    .map(|i| ctx.tensor(&format!("policy.robot.{r}.history.{i}"), &head.history_shape()))
                    .collect::<Result<_>>()?;
                Ok(ParkedRobot { steps: 0, history, parked: 0 })
            })
            .collect::<Result<Vec<_>>>()?;
        let batch = if batch > 1 {
            let rows = ctx.tensor("policy.batch.rows", &[MAX_TOKENS, d])?;
            let mut feature_plans = Vec::with_capacity(MAX_TOKENS);
            for t in 1..=MAX_TOKENS {
                let mut plan = PlanBuilder::new(ctx).without_timestamps();
                plan.stage("head");
                ops::check_finite(&mut plan, &rows, 0, t * d, HIDDEN_FLAG, &flags)?;
                head.record_feature(&mut plan, &rows, t)?;
                ops::check_finite(&mut plan, head.feature(), 0, d, FEATURE_FLAG, &flags)?;
                feature_plans.push(plan.finish()?);
            }
            Some(Batched {
                size: batch,
                media: ctx.tensor("policy.batch.media", &[batch * media.rows(), media.cols()])?,
                flags: ctx.tensor("policy.batch.flags", &[batch])?,
                rows,
                feature_plans,
                decoder_plans: HashMap::new(),
                readback: Readback::new(ctx, "policy.batch.readback", batch as u64 * READBACK_BYTES)?,
                out: vec![StepReadback::default(); batch],
            })
        } else {
            None
        };
        Ok(Self {
            decoder,
            head,
            decoder_plans,
            head_plans,
            flags,
            readback,
            steps: 0,
            current: 0,
            out: StepReadback::default(),
            last: (0, 0),
            robots,
            active: Some(0),
            batch,
        })
    }

    /// Robots one [`PolicyCore::step_batch`] runs together at most (1: no batching).
    pub(crate) fn max_batch(&self) -> usize {
        self.batch.as_ref().map_or(1, |b| b.size)
    }

    /// Everything a step checks of `robot`'s id, prompt and state, without writing anything.
    pub(crate) fn check_entry(&self, robot: usize, ids: &[u32], robot_obs: &[f32]) -> Result<()> {
        self.check_robot(robot)?;
        self.decoder.check_prompt(ids)?;
        policy_head::check_state(robot_obs)
    }

    /// Batch slot `slot`'s robot state (checked), uploaded before the batch's submission.
    pub(crate) fn write_state_slot(&mut self, ctx: &GpuContext, slot: usize, robot_obs: &[f32]) -> Result<()> {
        self.head.write_state_slot(ctx, slot, robot_obs)
    }

    /// After the vision half's plan ran for batch slot `slot`: its media and the guard's flags
    /// into the slot (the plan's buffers are reused by the next robot's run).
    /// Returns the number of copies recorded.
    pub(crate) fn save_media_slot(&self, enc: &mut wgpu::CommandEncoder, slot: usize, media: &GpuTensor) -> usize {
        if let Some(b) = &self.batch {
            let bytes = media.buffer.size().min((media.numel() * 4) as u64);
            enc.copy_buffer_to_buffer(&media.buffer, 0, &b.media.buffer, slot as u64 * bytes, Some(bytes));
            enc.copy_buffer_to_buffer(&self.flags.buffer, 0, &b.flags.buffer, slot as u64 * 4, Some(4));
            return 2;
        }
        0
    }

    /// A plan for benchmarks: one decoder pass over `tokens` tokens (1 to the decoder's maximum)
    /// and the head's feature (stages `decoder`, `head`), then one LSTM step over a full window
    /// (`lstm`), reading whatever the buffers hold. With `profile` every dispatch is timed as a
    /// stage of its own (`bench --stage language --profile`).
    pub fn bench_plan(&self, ctx: &GpuContext, tokens: usize, media: &GpuTensor, profile: bool) -> Result<Plan> {
        if tokens == 0 || tokens > MAX_TOKENS {
            return Err(Error::BadInput { what: "tokens".into(), message: format!("{tokens} is not in 1..={MAX_TOKENS}") });
        }
        let mut plan = if profile { PlanBuilder::profiling(ctx) } else { PlanBuilder::new(ctx) };
        plan.stage("decoder");
        self.decoder.record(&mut plan, tokens, media)?;
        plan.stage("head");
        self.head.record_feature(&mut plan, self.decoder.hidden(), tokens)?;
        plan.stage("lstm");
        self.head.record_step(&mut plan, self.head.window(), None, (LSTM_FLAG, HEADS_FLAG, &self.flags))?;
        plan.finish()
    }

    /// Robot slots (chosen at load).
    pub fn robots(&self) -> usize {
        self.robots.len()
    }

    /// An error naming `robot` when it is not a slot.
    pub(crate) fn check_robot(&self, robot: usize) -> Result<()> {
        if robot < self.robots.len() {
            return Ok(());
        }
        Err(Error::BadInput {
            what: "robot".into(),
            message: format!("id {robot} is not one of the {} robot slots chosen at load (0..{})", self.robots.len(), self.robots.len()),
        })
    }

    /// Make `robot`'s history the one the next step reads and extends: park the active robot's
    /// history (a GPU copy of its current buffer), bring `robot`'s back into buffer 0. Nothing is
    /// copied when `robot` is already active or a history is empty. The copies are submitted
    /// here, so they run before the next step's commands.
    pub(crate) fn select_robot(&mut self, ctx: &GpuContext, robot: usize) -> Result<()> {
        self.check_robot(robot)?;
        if self.active == Some(robot) {
            return Ok(());
        }
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.park_active(&mut enc);
        let next = &self.robots[robot];
        if let (true, Some(buf)) = (next.steps > 0, next.history.get(next.parked)) {
            self.head.restore_history(&mut enc, buf);
        }
        self.steps = next.steps;
        self.current = 0;
        self.active = Some(robot);
        ctx.queue.submit([enc.finish()]);
        Ok(())
    }

    /// Copy the active robot's history (if any) out of the head's buffers into its parking;
    /// returns the number of copies recorded.
    fn park_active(&mut self, enc: &mut wgpu::CommandEncoder) -> usize {
        let Some(active) = self.active.take() else { return 0 };
        let parked = &mut self.robots[active];
        parked.steps = self.steps;
        if let (true, Some(buf)) = (self.steps > 0, parked.history.get(parked.parked)) {
            self.head.save_history(enc, self.current, buf);
            return 1;
        }
        0
    }

    /// Clear `robot`'s history (its next step starts a subtask).
    pub(crate) fn reset_robot(&mut self, robot: usize) -> Result<()> {
        self.check_robot(robot)?;
        if self.active == Some(robot) {
            self.reset();
        } else {
            self.robots[robot].steps = 0;
        }
        Ok(())
    }

    /// `robot`'s steps since its reset.
    pub(crate) fn robot_steps(&self, robot: usize) -> usize {
        if self.active == Some(robot) {
            self.steps
        } else {
            self.robots.get(robot).map_or(0, |r| r.steps)
        }
    }

    /// Every plan recorded at load (for the warm-up).
    pub(crate) fn plans(&self) -> impl Iterator<Item = &Plan> {
        let batch = self.batch.iter().flat_map(|b| b.feature_plans.iter());
        self.decoder_plans.iter().chain(self.head_plans.iter()).chain(batch)
    }

    /// The non-finite guard's flags word, for the plans that run before this half's (the media).
    pub(crate) fn flags(&self) -> &GpuTensor {
        &self.flags
    }

    /// GPU ms per stage of the last step (plans built with timestamps).
    pub fn stage_gpu_ms(&self, ctx: &GpuContext) -> Result<Vec<(String, f64)>> {
        let mut v = self.decoder_plans[self.last.0].stage_gpu_ms(ctx)?.unwrap_or_default();
        v.extend(self.head_plans[self.last.1].stage_gpu_ms(ctx)?.unwrap_or_default());
        Ok(v)
    }

    /// Clear the active robot's history.
    pub fn reset(&mut self) {
        self.steps = 0;
        self.current = 0;
    }

    /// The active robot's steps since its last reset.
    pub fn steps_since_reset(&self) -> usize {
        self.steps
    }

    /// Benchmarks: from now on run as if the history were full (the LSTM over `window`
    /// features, the steady state of a long subtask), whatever the history holds.
    pub fn assume_full_history(&mut self) {
        let window = self.head.window();
        self.steps = self.steps.max(window);
        for r in &mut self.robots {
            r.steps = r.steps.max(window);
        }
    }

    /// Upload the robot state and the prompt (each checked before it is written); returns the
    /// plans to run this step.
    pub(crate) fn prepare(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<(usize, usize)> {
        if ids.is_empty() {
            return Err(Error::BadInput { what: "prompt".into(), message: "has no token".into() });
        }
        self.head.write_state(ctx, robot_obs)?;
        self.decoder.write_prompt(ctx, ids)?;
        let window = self.head.window();
        let head = if self.steps >= window { window + self.current } else { self.steps };
        Ok((ids.len() - 1, head))
    }

    /// Clear the non-finite guard's flags: the first command of a step, before any plan.
    pub(crate) fn clear_flags(&self, enc: &mut wgpu::CommandEncoder) {
        enc.clear_buffer(&self.flags.buffer, 0, None);
    }

    /// Record the step's decoder and head plans and the readback of the action and the flags;
    /// what is recorded is added to `stats`.
    pub(crate) fn encode(&mut self, enc: &mut wgpu::CommandEncoder, plans: (usize, usize), stats: &mut PlanStats) {
        self.last = plans;
        self.decoder_plans[plans.0].encode_counted(enc, stats);
        self.head_plans[plans.1].encode_counted(enc, stats);
        stats.other_copies += self.readback.copy_from_at(enc, &self.head.output().buffer, 0, 0, HEAD_BYTES);
        stats.other_copies += self.readback.copy_from_at(enc, &self.flags.buffer, 0, FLAGS_OFFSET, FLAGS_BYTES);
    }

    /// Read the action and the guard's flags back. Only a step whose internals and action are
    /// all finite advances the history; any other returns an error and leaves it as it was.
    pub(crate) fn finish(&mut self, ctx: &GpuContext) -> Result<HeadOutput> {
        self.readback.read_into(ctx, as_floats(std::slice::from_mut(&mut self.out)))?;
        let out = head_output(&self.out)?;
        if self.last.1 >= self.head.window() {
            // The shifted history was written into the other buffer.
            self.current = 1 - self.current;
        }
        self.steps += 1;
        Ok(out)
    }

    /// The language half of a batch of distinct robots, `entries[slot] = (robot, prompt)`, their
    /// states already in the head's slots ([`PolicyCore::write_state_slot`]) and `enc` holding
    /// the vision half's runs, each followed by [`PolicyCore::save_media_slot`]. Records the
    /// decoder once over every robot's padded prompt, then per robot its pooling over its real
    /// rows and its LSTM head with its own history, submits `enc` once and reads every robot's
    /// action and guard flags back at once. One result per robot: a robot whose flags are set
    /// gets its error and keeps its history, the others advance. An `Err` (a bug, a lost device)
    /// concerns the whole batch. What is recorded into `enc` is added to `stats`.
    pub(crate) fn step_batch(
        &mut self,
        ctx: &GpuContext,
        mut enc: wgpu::CommandEncoder,
        entries: &[(usize, &[u32])],
        stats: &mut PlanStats,
    ) -> Result<Vec<Result<HeadOutput>>> {
        let no_batch = || Error::shape("policy", "a batch on a policy loaded for batches of 1".to_string());
        let size = self.batch.as_ref().ok_or_else(no_batch)?.size;
        let n = entries.len();
        let distinct = entries.iter().enumerate().all(|(i, (r, _))| entries[..i].iter().all(|(o, _)| o != r));
        if n == 0 || n > size || !distinct || entries.iter().any(|(r, _)| *r >= self.robots.len()) {
            let robots: Vec<usize> = entries.iter().map(|(r, _)| *r).collect();
            return Err(Error::shape("policy", format!("batch of robots {robots:?}: 1..={size} distinct slots")));
        }
        let prompts: Vec<&[u32]> = entries.iter().map(|(_, ids)| *ids).collect();
        let t = self.decoder.write_prompts(ctx, &prompts)?;
        if let Some(batch) = self.batch.as_mut().filter(|b| !b.decoder_plans.contains_key(&(n, t))) {
            let mut plan = PlanBuilder::new(ctx).without_timestamps();
            plan.stage("decoder");
            self.decoder.record_batch(&mut plan, n, t, &batch.media)?;
            batch.decoder_plans.insert((n, t), plan.finish()?);
        }
        // Nothing fails from here to the submission: every history goes to its parking.
        stats.other_copies += self.park_active(&mut enc);
        self.steps = 0;
        self.current = 0;
        let batch = self.batch.as_mut().ok_or_else(no_batch)?;
        let Some(plan) = batch.decoder_plans.get(&(n, t)) else { return Err(no_batch()) };
        plan.encode_counted(&mut enc, stats);
        let row_bytes = (self.head.feature().numel() * 4) as u64;
        let hidden = self.decoder.hidden();
        let window = self.head.window();
        for (slot, &(robot, ids)) in entries.iter().enumerate() {
            let r = &self.robots[robot];
            enc.copy_buffer_to_buffer(&batch.flags.buffer, slot as u64 * 4, &self.flags.buffer, 0, Some(4));
            if r.steps > 0 {
                self.head.restore_history(&mut enc, &r.history[r.parked]);
                stats.other_copies += 1;
            }
            // The arm state and the gripper embedding row (a batch's head has both slot buffers).
            self.head.load_state_slot(&mut enc, slot);
            let rows = ids.len() as u64;
            enc.copy_buffer_to_buffer(&hidden.buffer, (slot * t) as u64 * row_bytes, &batch.rows.buffer, 0, Some(rows * row_bytes));
            stats.other_copies += 4;
            batch.feature_plans[ids.len() - 1].encode_counted(&mut enc, stats);
            // From buffer 0, where the history was restored: appended in place before the
            // window (the new entry lies past the parked length, so parking it back leaves a
            // failed step's history as it was), shifted into buffer 1 once it is full.
            let full = r.steps >= window;
            self.head_plans[if full { window } else { r.steps }].encode_counted(&mut enc, stats);
            if full {
                self.head.save_history(&mut enc, 1, &r.history[1 - r.parked]);
            } else {
                self.head.save_history(&mut enc, 0, &r.history[r.parked]);
            }
            stats.other_copies += 1;
            let at = slot as u64 * READBACK_BYTES;
            stats.other_copies += batch.readback.copy_from_at(&mut enc, &self.head.output().buffer, 0, at, HEAD_BYTES);
            stats.other_copies += batch.readback.copy_from_at(&mut enc, &self.flags.buffer, 0, at + FLAGS_OFFSET, FLAGS_BYTES);
        }
        ctx.queue.submit([enc.finish()]);
        batch.readback.read_into(ctx, as_floats(&mut batch.out[..n]))?;
        let mut results = Vec::with_capacity(n);
        for (slot, &(robot, _)) in entries.iter().enumerate() {
            let out = head_output(&batch.out[slot]);
            if out.is_ok() {
                let r = &mut self.robots[robot];
                if r.steps >= window {
                    r.parked = 1 - r.parked;
                }
                r.steps += 1;
            }
            results.push(out);
        }
        Ok(results)
    }

    /// One step of the language half with the media already in place (the decoder fixture).
    pub fn step_with_media(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<HeadOutput> {
        let plans = self.prepare(ctx, ids, robot_obs)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.clear_flags(&mut enc);
        self.encode(&mut enc, plans, &mut PlanStats::default());
        ctx.queue.submit([enc.finish()]);
        self.finish(ctx)
    }

    /// [`Probe::Hidden`], [`Probe::Pooled`], [`Probe::Feature`], [`Probe::LstmOut`] of the last step.
    pub fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>> {
        match probe {
            Probe::Hidden => self.decoder.read_hidden(ctx),
            Probe::Pooled | Probe::Feature | Probe::LstmOut => self.head.probe(ctx, probe),
            other => Err(other.absent("the language half")),
        }
    }
}
