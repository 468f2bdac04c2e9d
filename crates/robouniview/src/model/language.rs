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
use crate::ops::WeightStorage;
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

/// Decoder + policy head over a media tensor: the language half of a step.
pub struct PolicyCore {
    decoder: Decoder,
    head: PolicyHead,
    /// `decoder_plans[t - 1]`: the decoder and feature pooling for a prompt of t tokens.
    decoder_plans: Vec<Plan>,
    /// `head_plans[n - 1]` for history n = 1..=window, and `head_plans[window]`: full history
    /// with the oldest entry dropped first.
    head_plans: Vec<Plan>,
    readback: Readback,
    /// Steps since the last reset.
    steps: usize,
    out: [f32; 8],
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
        let decoder = Decoder::new(ctx, w.decoder, dc, media.rows())?;
        let head = PolicyHead::new(ctx, w.head, pc, dc.d_model)?;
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
        Ok(Self { decoder, head, decoder_plans, head_plans, readback, steps: 0, out: [0.0; 8], last: (0, 0) })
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
        self.head.write_state(ctx, robot_obs)?;
        self.decoder.write_prompt(ctx, ids)?;
        let window = self.head.window();
        let head = if self.steps >= window { window } else { self.steps };
        Ok((ids.len() - 1, head))
    }

    pub(crate) fn encode(&mut self, enc: &mut wgpu::CommandEncoder, plans: (usize, usize)) {
        self.last = plans;
        self.decoder_plans[plans.0].encode(enc);
        self.head_plans[plans.1].encode(enc);
        self.readback.copy_from(enc, &self.head.output().buffer, 0, 32);
    }

    pub(crate) fn finish(&mut self, ctx: &GpuContext) -> Result<HeadOutput> {
        self.readback.read_into(ctx, &mut self.out)?;
        self.steps += 1;
        let mut arm = [0f32; ARM_DIMS];
        arm.copy_from_slice(&self.out[..ARM_DIMS]);
        let prob = self.out[ARM_DIMS];
        if arm.iter().chain(std::iter::once(&prob)).any(|v| !v.is_finite()) {
            return Err(Error::NonFinite { name: "action (check the weights and inputs)".into() });
        }
        Ok(HeadOutput { arm, gripper: if prob > 0.5 { 1.0 } else { -1.0 }, gripper_prob: prob })
    }

    /// One step of the language half with the media already in place (the decoder fixture).
    pub fn step_with_media(&mut self, ctx: &GpuContext, ids: &[u32], robot_obs: &[f32]) -> Result<HeadOutput> {
        let plans = self.prepare(ctx, ids, robot_obs)?;
        let mut enc = ctx.device.create_command_encoder(&Default::default());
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
