//! The language half of a control step: the decoder over the prompt and the media, the policy
//! head's pooling, state embedding, LSTM history and action heads. Plans are recorded at load,
//! one per prompt length 1..=32 for the decoder and one per history length for the head.

use super::config::LanguageConfig;
use super::decoder::{self, Decoder, MAX_TOKENS};
use super::loader::{Gpu, HasWeights, Kind, Loader, Scope};
use super::policy_head::{self, PolicyHead, ARM_DIMS};
use super::probe::Probe;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, Plan, PlanBuilder, Readback};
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

/// Decoder + policy head over a media tensor: the language half of a step.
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
    out: [f32; 9],
    /// The plans the last step ran.
    last: (usize, usize),
}

impl PolicyCore {
    /// The language half alone over `media` (`[rows, media_width]`, written by the caller), its
    /// tensors validated in `src` first (the decoder fixture; a policy loads both halves together).
    pub fn load(ctx: &GpuContext, src: &dyn WeightSource, storage: WeightStorage, cfg: &LanguageConfig, media: &GpuTensor) -> Result<Self> {
        let w = Loader::load_validated(ctx, src, storage, cfg)?;
        Self::new(ctx, w, cfg, media, false)
    }

    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, cfg: &LanguageConfig, media: &GpuTensor, timestamps: bool) -> Result<Self> {
        let builder = |ctx| if timestamps { PlanBuilder::new(ctx) } else { PlanBuilder::new(ctx).without_timestamps() };
        let (dc, pc) = (&cfg.decoder, &cfg.policy);
        let d = dc.d_model;
        let decoder = Decoder::new(ctx, w.decoder, dc, media.rows())?;
        let head = PolicyHead::new(ctx, w.head, pc, d)?;
        let flags = ctx.tensor("policy.flags", &[1])?;
        let mut decoder_plans = Vec::with_capacity(MAX_TOKENS);
        for t in 1..=MAX_TOKENS {
            let mut plan = builder(ctx);
            plan.stage("decoder");
            decoder.record(&mut plan, t, media)?;
            ops::check_finite(&mut plan, decoder.hidden(), 0, t * d, HIDDEN_FLAG, &flags)?;
            plan.stage("head");
            head.record_feature(&mut plan, decoder.hidden(), t)?;
            ops::check_finite(&mut plan, head.feature(), 0, d, FEATURE_FLAG, &flags)?;
            decoder_plans.push(plan.finish()?);
        }
        let mut head_plans = Vec::with_capacity(pc.window + 2);
        let steps = (1..=pc.window).map(|n| (n, None)).chain([(pc.window, Some(0)), (pc.window, Some(1))]);
        for (n, shift_from) in steps {
            let mut plan = builder(ctx);
            plan.stage("lstm");
            head.record_step(&mut plan, n, shift_from, (LSTM_FLAG, HEADS_FLAG, &flags))?;
            head_plans.push(plan.finish()?);
        }
        let readback = Readback::new(ctx, "policy.readback", 9 * 4)?;
        Ok(Self { decoder, head, decoder_plans, head_plans, flags, readback, steps: 0, current: 0, out: [0.0; 9], last: (0, 0) })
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

    pub fn reset(&mut self) {
        self.steps = 0;
        self.current = 0;
    }

    /// Steps since the last reset.
    pub fn steps_since_reset(&self) -> usize {
        self.steps
    }

    /// Benchmarks: from now on run as if the history were full (the LSTM over `window`
    /// features, the steady state of a long subtask), whatever the history holds.
    pub fn assume_full_history(&mut self) {
        self.steps = self.steps.max(self.head.window());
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

    pub(crate) fn encode(&mut self, enc: &mut wgpu::CommandEncoder, plans: (usize, usize)) {
        self.last = plans;
        self.decoder_plans[plans.0].encode(enc);
        self.head_plans[plans.1].encode(enc);
        self.readback.copy_from_at(enc, &self.head.output().buffer, 0, 0, 32);
        self.readback.copy_from_at(enc, &self.flags.buffer, 0, 32, 4);
    }

    /// Read the action and the guard's flags back. Only a step whose internals and action are
    /// all finite advances the history; any other returns an error and leaves it as it was.
    pub(crate) fn finish(&mut self, ctx: &GpuContext) -> Result<HeadOutput> {
        self.readback.read_into(ctx, &mut self.out)?;
        let flags = self.out[8].to_bits();
        if flags != 0 {
            return Err(non_finite(flags));
        }
        let mut arm = [0f32; ARM_DIMS];
        arm.copy_from_slice(&self.out[..ARM_DIMS]);
        let prob = self.out[ARM_DIMS];
        if arm.iter().chain(std::iter::once(&prob)).any(|v| !v.is_finite()) {
            return Err(Error::NonFiniteStep { stage: "action".into(), later: Vec::new() });
        }
        if self.last.1 >= self.head.window() {
            // The shifted history was written into the other buffer.
            self.current = 1 - self.current;
        }
        self.steps += 1;
        Ok(HeadOutput { arm, gripper: if prob > 0.5 { 1.0 } else { -1.0 }, gripper_prob: prob })
    }

    /// One step of the language half with the media already in place (the decoder fixture).
    pub fn step_with_media(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<HeadOutput> {
        let plans = self.prepare(ctx, ids, robot_obs)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
        self.clear_flags(&mut enc);
        self.encode(&mut enc, plans);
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
