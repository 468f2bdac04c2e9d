//! Policy head (docs/model.md §7): max-pool over the prompt's tokens, plus the robot-state embedding,
//! into a 12-step history; a 4-layer LSTM over the most recent min(t, 12) features from a zero
//! state; MLP heads for the 6 arm actions (tanh) and the gripper (sigmoid, thresholded at 0.5).

use super::Loader;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::matmul::MatView;
use crate::ops::{self, Activation, Linear};
use crate::weights::{Init, TensorSpec};

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyConfig {
    pub lstm_hidden: usize,
    pub lstm_layers: usize,
    pub window: usize,
    /// Hidden widths of both MLP heads.
    pub mlp: Vec<usize>,
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self { lstm_hidden: 1024, lstm_layers: 4, window: 12, mlp: vec![1024, 512, 256] }
    }
}

impl PolicyConfig {
    pub fn validate(&self) -> Result<()> {
        if self.lstm_hidden == 0 || self.lstm_layers == 0 || self.window == 0 || self.mlp.contains(&0) {
            return Err(Error::Config(format!("policy: {self:?}")));
        }
        Ok(())
    }
}

pub const PREFIX: &str = "lm_head.";
pub const ARM_DIMS: usize = 6;

fn lin(name: String, n: usize, k: usize) -> [TensorSpec; 2] {
    TensorSpec::linear(&name, n, k)
}

struct Specs {
    rnn: Vec<[TensorSpec; 4]>, // weight_ih, weight_hh, bias_ih, bias_hh
    actions: Vec<[TensorSpec; 2]>,
    gripper: Vec<[TensorSpec; 2]>,
    arm: [TensorSpec; 2],
    grip_embed: TensorSpec,
    state: [TensorSpec; 2],
}

fn specs(c: &PolicyConfig, d: usize) -> Specs {
    let h = c.lstm_hidden;
    let rnn = (0..c.lstm_layers)
        .map(|l| {
            let n = |s: &str| format!("{PREFIX}rnn.{s}_l{l}");
            let input = if l == 0 { d } else { h };
            [
                TensorSpec::new(n("weight_ih"), &[4 * h, input], Init::FanIn(h)),
                TensorSpec::new(n("weight_hh"), &[4 * h, h], Init::FanIn(h)),
                TensorSpec::new(n("bias_ih"), &[4 * h], Init::Small),
                TensorSpec::new(n("bias_hh"), &[4 * h], Init::Small),
            ]
        })
        .collect();
    let mlp = |head: &str, out: usize| {
        let mut widths = vec![h];
        widths.extend(&c.mlp);
        widths.push(out);
        (0..widths.len() - 1).map(|i| lin(format!("{PREFIX}{head}.mlp.{}", 2 * i), widths[i + 1], widths[i])).collect::<Vec<_>>()
    };
    Specs {
        rnn,
        actions: mlp("actions", ARM_DIMS),
        gripper: mlp("gripper", 1),
        arm: lin(format!("{PREFIX}embed_arm_state.0"), d, ARM_DIMS),
        grip_embed: TensorSpec::new(format!("{PREFIX}embed_gripper_state.0.weight"), &[2, d], Init::Std(1.0)),
        state: lin(format!("{PREFIX}embed_state"), d, 2 * d),
    }
}

pub fn tensor_specs(c: &PolicyConfig, d: usize) -> Vec<TensorSpec> {
    let s = specs(c, d);
    let mut v: Vec<TensorSpec> = s.rnn.into_iter().flatten().collect();
    v.extend(s.actions.into_iter().flatten());
    v.extend(s.gripper.into_iter().flatten());
    v.extend(s.arm);
    v.push(s.grip_embed);
    v.extend(s.state);
    v
}

struct LstmLayer {
    w_ih: Linear, // bias = bias_ih + bias_hh
    w_hh: Linear,
}

pub struct PolicyHead {
    pub cfg: PolicyConfig,
    d: usize,
    lstm: Vec<LstmLayer>,
    actions: Vec<Linear>,
    gripper: Vec<Linear>,
    arm: Linear,
    /// Host copy of embed_gripper_state (2 x d): the row is chosen per step on the host.
    grip_embed: Vec<f32>,
    state: Linear,
    /// Per step: [arm obs (6, padded to 8)] and [relu(arm) | relu(gripper embedding)].
    pub arm_obs: GpuTensor,
    pub state_in: GpuTensor,
    /// pooled + state embedding: the LSTM input of this step.
    pub feature: GpuTensor,
    /// The max-pooled hidden state (before the state embedding), kept for verification.
    pub pooled: GpuTensor,
    history: GpuTensor,
    shift: GpuTensor,
    pre: GpuTensor,
    c: GpuTensor,
    hout: [GpuTensor; 2],
    mlp_a: GpuTensor,
    mlp_b: GpuTensor,
    /// [6 actions (tanh), gripper probability, unused].
    pub out: GpuTensor,
    /// The LSTM output of this step (last layer, newest position).
    pub lstm_out: GpuTensor,
}

impl PolicyHead {
    pub fn load(ctx: &GpuContext, loader: &Loader, c: &PolicyConfig, d: usize) -> Result<Self> {
        c.validate()?;
        let s = specs(c, d);
        let h = c.lstm_hidden;
        let mut lstm = Vec::new();
        for l in &s.rnn {
            let b_ih = loader.src.load(&l[2])?;
            let b_hh = loader.src.load(&l[3])?;
            let bias: Vec<f32> = b_ih.iter().zip(&b_hh).map(|(a, b)| a + b).collect();
            let mut w_ih = loader.linear(&l[0], None)?;
            w_ih.bias = Some(ctx.upload(&l[2].name, &[4 * h], &bias)?);
            lstm.push(LstmLayer { w_ih, w_hh: loader.linear(&l[1], None)? });
        }
        let mlp = |specs: &[[TensorSpec; 2]]| specs.iter().map(|p| loader.linear(&p[0], Some(&p[1]))).collect::<Result<Vec<_>>>();
        let widest = c.mlp.iter().copied().max().unwrap_or(1);
        Ok(Self {
            cfg: c.clone(),
            d,
            lstm,
            actions: mlp(&s.actions)?,
            gripper: mlp(&s.gripper)?,
            arm: loader.linear(&s.arm[0], Some(&s.arm[1]))?,
            grip_embed: loader.src.load(&s.grip_embed)?,
            state: loader.linear(&s.state[0], Some(&s.state[1]))?,
            arm_obs: ctx.tensor("policy.arm_obs", &[1, ARM_DIMS])?,
            state_in: ctx.tensor("policy.state_in", &[1, 2 * d])?,
            feature: ctx.tensor("policy.feature", &[1, d])?,
            pooled: ctx.tensor("policy.pooled", &[1, d])?,
            history: ctx.tensor("policy.history", &[c.window, d])?,
            shift: ctx.tensor("policy.shift", &[c.window, d])?,
            pre: ctx.tensor("policy.pre", &[c.window, 4 * h])?,
            c: ctx.tensor("policy.c", &[h])?,
            hout: [ctx.tensor("policy.h0", &[c.window, h])?, ctx.tensor("policy.h1", &[c.window, h])?],
            mlp_a: ctx.tensor("policy.mlp_a", &[1, widest])?,
            mlp_b: ctx.tensor("policy.mlp_b", &[1, widest])?,
            out: ctx.tensor("policy.out", &[8])?,
            lstm_out: ctx.tensor("policy.lstm_out", &[1, h])?,
        })
    }

    /// Host half of the state embedding: relu(embed_gripper_state[(obs14 + 1) / 2]) written into
    /// `grip` (d values). The index is `((obs[14] + 1) / 2)` cast to an integer (toward zero), as
    /// the authors do, clamped to {0, 1}.
    pub fn gripper_embedding(&self, gripper_obs: f32, grip: &mut Vec<f32>) {
        let idx = (((gripper_obs + 1.0) / 2.0) as i64).clamp(0, 1) as usize;
        grip.clear();
        grip.extend(self.grip_embed[idx * self.d..(idx + 1) * self.d].iter().map(|v| v.max(0.0)));
    }

    /// Pool the decoder's `t` hidden rows and add the state embedding into `feature`.
    pub fn record_feature(&self, plan: &mut PlanBuilder, hidden: &GpuTensor, t: usize) -> Result<()> {
        let d = self.d;
        ops::max_rows(plan, hidden, t, &self.pooled)?;
        ops::copy(plan, &self.pooled, 0, &self.feature, 0, d)?;
        ops::matmul(plan, self.arm_obs.mat(), 1, &self.arm, MatView { t: &self.state_in, offset: 0, ld: 2 * d }, Activation::Relu, false)?;
        ops::matmul(plan, self.state_in.mat(), 1, &self.state, self.feature.mat(), Activation::None, true)
    }

    /// Store this step's feature as history entry `n - 1` (after dropping the oldest when
    /// `shift`), run the LSTM over entries 0..n from a zero state, and the MLP heads.
    pub fn record_step(&self, plan: &mut PlanBuilder, n: usize, shift: bool) -> Result<()> {
        let c = &self.cfg;
        let (d, h, w) = (self.d, c.lstm_hidden, c.window);
        if n == 0 || n > w || (shift && n != w) {
            return Err(Error::shape("policy_head", format!("history step n={n} shift={shift} (window {w})")));
        }
        if shift {
            ops::copy(plan, &self.history, d, &self.shift, 0, (w - 1) * d)?;
            ops::copy(plan, &self.shift, 0, &self.history, 0, (w - 1) * d)?;
        }
        ops::copy(plan, &self.feature, 0, &self.history, (n - 1) * d, d)?;
        let mut input = &self.history;
        for (li, layer) in self.lstm.iter().enumerate() {
            let hout = &self.hout[li % 2];
            ops::matmul(plan, input.mat(), n, &layer.w_ih, self.pre.mat(), Activation::None, false)?;
            for t in 0..n {
                if t > 0 {
                    let prev = MatView { t: hout, offset: (t - 1) * h, ld: h };
                    let gates = MatView { t: &self.pre, offset: t * 4 * h, ld: 4 * h };
                    ops::matmul(plan, prev, 1, &layer.w_hh, gates, Activation::None, true)?;
                }
                ops::lstm_cell(plan, &self.pre, t * 4 * h, &self.c, hout, t * h, t == 0)?;
            }
            input = hout;
        }
        ops::copy(plan, input, (n - 1) * h, &self.lstm_out, 0, h)?;
        self.record_mlp(plan, &self.actions, Activation::Tanh, 0)?;
        self.record_mlp(plan, &self.gripper, Activation::Sigmoid, ARM_DIMS)
    }

    fn record_mlp(&self, plan: &mut PlanBuilder, layers: &[Linear], last_act: Activation, out_offset: usize) -> Result<()> {
        let bufs = [&self.mlp_a, &self.mlp_b];
        let mut x = self.lstm_out.mat();
        for (i, l) in layers.iter().enumerate() {
            let last = i + 1 == layers.len();
            let y = if last {
                MatView { t: &self.out, offset: out_offset, ld: l.n() }
            } else {
                MatView { t: bufs[i % 2], offset: 0, ld: l.n() }
            };
            ops::matmul(plan, x, 1, l, y, if last { last_act } else { Activation::Relu }, false)?;
            x = y;
        }
        Ok(())
    }
}
