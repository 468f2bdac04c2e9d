//! Policy head (docs/model.md §7): max-pool over the prompt's tokens, plus the robot-state embedding,
//! into a 12-step history; a 4-layer LSTM over the most recent min(t, 12) features from a zero
//! state; MLP heads for the 6 arm actions (tanh) and the gripper (sigmoid, thresholded at 0.5).

use super::config::{Bounds, WIDTH};
use super::loader::{Gpu, Kind, LinearParts, Scope};
use super::probe::Probe;
use crate::error::{Error, Result};
use crate::gpu::{GpuContext, GpuTensor, PlanBuilder};
use crate::ops::matmul::{LstmCell, MatView};
use crate::ops::{self, Activation, Linear};
use crate::weights::Init;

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
        WIDTH.check("policy.lstm_hidden", self.lstm_hidden)?;
        LSTM_LAYERS.check("policy.lstm_layers", self.lstm_layers)?;
        WINDOW.check("policy.window", self.window)?;
        MLP_LAYERS.check("policy.mlp (count)", self.mlp.len())?;
        for (i, w) in self.mlp.iter().enumerate() {
            WIDTH.check(&format!("policy.mlp[{i}]"), *w)?;
        }
        Ok(())
    }
}

/// LSTM layers (paper 4).
pub const LSTM_LAYERS: Bounds<usize> = Bounds::new(1, 16);
/// History length (paper 12). The head records one plan per history length, each running the
/// LSTM over up to `window` features, so the plans grow with its square.
pub const WINDOW: Bounds<usize> = Bounds::new(1, 64);
/// Hidden layers of each MLP head (paper 3).
pub const MLP_LAYERS: Bounds<usize> = Bounds::new(0, 8);

pub const ARM_DIMS: usize = 6;
/// Floats of the head's output buffer: the arm, the gripper probability, one float of padding
/// (the step's readback record, `language::StepReadback`, starts with it).
pub const OUTPUT_FLOATS: usize = ARM_DIMS + 2;
/// `arm_obs` padded to one 32-byte element: the CPU matmul kernels read x 8 floats at a time and
/// ran `embed_arm_state` on the slow generic kernel while the buffer held 6.
const ARM_OBS_COLS: usize = 8;

/// Length of CALVIN's `robot_obs`: tcp position (3), euler angles (3), gripper width, 7 joint
/// angles, gripper action (+1 open / -1 closed). The head reads `obs[0..6]` (arm) and `obs[14]`.
pub const ROBOT_OBS_LEN: usize = 15;

struct LstmLayer<K: Kind> {
    /// `weight_ih` with the bias `bias_ih + bias_hh`.
    w_ih: K::Linear,
    w_hh: K::Linear,
}

pub(crate) struct Weights<K: Kind> {
    lstm: Vec<LstmLayer<K>>,
    actions: Vec<K::Linear>,
    gripper: Vec<K::Linear>,
    arm: K::Linear,
    /// embed_gripper_state `[2, d]`, on the host: the row is chosen per step.
    grip_embed: K::Host,
    state: K::Linear,
}

/// The head's tensors (`lm_head.*`) over features of width `d`.
pub(crate) fn weights<K: Kind>(vb: &Scope<K>, c: &PolicyConfig, d: usize) -> Result<Weights<K>> {
    c.validate()?;
    let h = c.lstm_hidden;
    let head = vb.pp("lm_head");
    // torch.nn.LSTM: `rnn.{weight_ih,weight_hh,bias_ih,bias_hh}_l{layer}`, gate rows i, f, g, o,
    // each a block of h. Loaded with the blocks interleaved (a unit's four gates side by side),
    // which the fused step of `ops::matmul::matmul_lstm` and `lstm_cell` read.
    let rnn = head.pp("rnn");
    let lstm_layer = |l: usize| -> Result<LstmLayer<K>> {
        let input = if l == 0 { d } else { h };
        let bias = |which: &str| rnn.spec(&format!("bias_{which}_l{l}"), &[4 * h], Init::Small);
        let w_ih = LinearParts::new(rnn.spec(&format!("weight_ih_l{l}"), &[4 * h, input], Init::FanIn(h)))
            .bias(bias("ih"))
            .bias(bias("hh"))
            .interleave_gates(4);
        let w_hh = LinearParts::new(rnn.spec(&format!("weight_hh_l{l}"), &[4 * h, h], Init::FanIn(h))).interleave_gates(4);
        Ok(LstmLayer { w_ih: rnn.linear_parts(w_ih)?, w_hh: rnn.linear_parts(w_hh)? })
    };
    // MLPTanhHead / MLPSigmoidHead: Linear, ReLU, ..., Linear at `mlp.{0,2,4,...}`.
    let mlp = |name: &str, out: usize| -> Result<Vec<K::Linear>> {
        let mut widths = vec![h];
        widths.extend(&c.mlp);
        widths.push(out);
        let m = head.pp(name).pp("mlp");
        widths.windows(2).enumerate().map(|(i, w)| m.linear(&(2 * i).to_string(), w[1], w[0])).collect()
    };
    Ok(Weights {
        lstm: (0..c.lstm_layers).map(lstm_layer).collect::<Result<_>>()?,
        actions: mlp("actions", ARM_DIMS)?,
        gripper: mlp("gripper", 1)?,
        arm: head.linear("embed_arm_state.0", d, ARM_DIMS)?,
        grip_embed: head.host("embed_gripper_state.0.weight", &[2, d], Init::Std(1.0))?,
        state: head.linear("embed_state", d, 2 * d)?,
    })
}

pub(crate) struct PolicyHead {
    cfg: PolicyConfig,
    d: usize,
    w: Weights<Gpu>,
    /// This step's gripper embedding row (host scratch).
    grip: Vec<f32>,
    /// Per step: [arm obs (6), 0, 0] and [relu(arm) | relu(gripper embedding)].
    arm_obs: GpuTensor,
    state_in: GpuTensor,
    /// pooled + state embedding: the LSTM input of this step.
    feature: GpuTensor,
    /// The max-pooled hidden state (before the state embedding).
    pooled: GpuTensor,
    /// Of the steps since the reset, oldest first, the LSTM's first input product
    /// `W_ih0 feature + b` `[window, 4h]` (all the LSTM reads of a feature, and it does not
    /// change when the window moves: each step computes one row, not the window's), in one of
    /// two buffers: a step past the window writes the shifted history into the other one, so a
    /// step that fails (non-finite internals, a lost device) leaves the history it read untouched.
    history: [GpuTensor; 2],
    pre: GpuTensor,
    c: GpuTensor,
    hout: [GpuTensor; 2],
    mlp_a: GpuTensor,
    mlp_b: GpuTensor,
    /// [6 actions (tanh), gripper probability, unused].
    out: GpuTensor,
    /// The LSTM output of this step (last layer, newest position).
    lstm_out: GpuTensor,
    /// Per robot of a batch: its `arm_obs` `[batch, 6]` and gripper embedding `[batch, d]`,
    /// uploaded before the batch's submission and copied into place before its head runs
    /// (empty for a batch of 1).
    arm_slots: Option<GpuTensor>,
    grip_slots: Option<GpuTensor>,
}

impl PolicyHead {
    /// `batch` (at least 1) robots' state slots for [`PolicyHead::write_state_slot`].
    pub(crate) fn new(ctx: &GpuContext, w: Weights<Gpu>, c: &PolicyConfig, d: usize, batch: usize) -> Result<Self> {
        let h = c.lstm_hidden;
        let slots = |name: &str, cols: usize| if batch > 1 { ctx.tensor(name, &[batch, cols]).map(Some) } else { Ok(None) };
        let widest = c.mlp.iter().copied().max().unwrap_or(1);
        Ok(Self {
            cfg: c.clone(),
            d,
            w,
            grip: Vec::with_capacity(d),
            arm_obs: ctx.tensor("policy.arm_obs", &[1, ARM_OBS_COLS])?,
            state_in: ctx.tensor("policy.state_in", &[1, 2 * d])?,
            feature: ctx.tensor("policy.feature", &[1, d])?,
            pooled: ctx.tensor("policy.pooled", &[1, d])?,
            history: [ctx.tensor("policy.history.0", &[c.window, 4 * h])?, ctx.tensor("policy.history.1", &[c.window, 4 * h])?],
            pre: ctx.tensor("policy.pre", &[c.window, 4 * h])?,
            c: ctx.tensor("policy.c", &[h])?,
            hout: [ctx.tensor("policy.h0", &[c.window, h])?, ctx.tensor("policy.h1", &[c.window, h])?],
            mlp_a: ctx.tensor("policy.mlp_a", &[1, widest])?,
            mlp_b: ctx.tensor("policy.mlp_b", &[1, widest])?,
            out: ctx.tensor("policy.out", &[OUTPUT_FLOATS])?,
            lstm_out: ctx.tensor("policy.lstm_out", &[1, h])?,
            arm_slots: slots("policy.arm_obs_slots", ARM_DIMS)?,
            grip_slots: slots("policy.grip_slots", d)?,
        })
    }

    pub(crate) fn window(&self) -> usize {
        self.cfg.window
    }

    /// The shape of one history buffer: `[window, 4 * lstm_hidden]`.
    pub(crate) fn history_shape(&self) -> [usize; 2] {
        [self.cfg.window, 4 * self.cfg.lstm_hidden]
    }

    /// The bytes of one history buffer ([`PolicyHead::history_shape`] f32).
    pub(crate) fn history_bytes(&self) -> u64 {
        (self.cfg.window * 4 * self.cfg.lstm_hidden * 4) as u64
    }

    /// Copy history buffer `current` into `dst` (a [`PolicyHead::history_shape`] tensor): park a robot's history.
    pub(crate) fn save_history(&self, enc: &mut wgpu::CommandEncoder, current: usize, dst: &GpuTensor) {
        enc.copy_buffer_to_buffer(&self.history[current].buffer, 0, &dst.buffer, 0, Some(self.history_bytes()));
    }

    /// Copy `src` (a [`PolicyHead::history_shape`] tensor) into history buffer 0: bring a parked history back.
    pub(crate) fn restore_history(&self, enc: &mut wgpu::CommandEncoder, src: &GpuTensor) {
        enc.copy_buffer_to_buffer(&src.buffer, 0, &self.history[0].buffer, 0, Some(self.history_bytes()));
    }

    /// This step's LSTM input: the pooled hidden state plus the state embedding `[1, d]`.
    pub(crate) fn feature(&self) -> &GpuTensor {
        &self.feature
    }

    /// The head's output `[6 actions (tanh), gripper probability, unused]`.
    pub(crate) fn output(&self) -> &GpuTensor {
        &self.out
    }

    /// This step's robot state (CALVIN `robot_obs`, [`ROBOT_OBS_LEN`] finite values): the arm
    /// part into `embed_arm_state`'s input, the gripper embedding row into the second half of
    /// `embed_state`'s input. Checked before anything is written.
    pub(crate) fn write_state(&mut self, ctx: &GpuContext, robot_obs: &[f32]) -> Result<()> {
        check_state(robot_obs)?;
        ctx.write_at(&self.arm_obs, 0, &robot_obs[..ARM_DIMS])?;
        self.gripper_embedding(robot_obs[ROBOT_OBS_LEN - 1]);
        ctx.write_at(&self.state_in, self.d, &self.grip)
    }

    /// [`PolicyHead::write_state`] into batch slot `slot`; [`PolicyHead::load_state_slot`] moves
    /// it into place inside the batch's command encoder.
    pub(crate) fn write_state_slot(&mut self, ctx: &GpuContext, slot: usize, robot_obs: &[f32]) -> Result<()> {
        check_state(robot_obs)?;
        self.gripper_embedding(robot_obs[ROBOT_OBS_LEN - 1]);
        let (Some(arm), Some(grip)) = (&self.arm_slots, &self.grip_slots) else {
            return Err(Error::shape("policy_head", "state slots of a policy loaded for batches of 1".to_string()));
        };
        ctx.write_at(arm, slot * ARM_DIMS, &robot_obs[..ARM_DIMS])?;
        ctx.write_at(grip, slot * self.d, &self.grip)
    }

    /// Copy slot `slot`'s state into the buffers the feature plan reads.
    pub(crate) fn load_state_slot(&self, enc: &mut wgpu::CommandEncoder, slot: usize) {
        if let (Some(arm), Some(grip)) = (&self.arm_slots, &self.grip_slots) {
            let (a, g) = ((ARM_DIMS * 4) as u64, (self.d * 4) as u64);
            enc.copy_buffer_to_buffer(&arm.buffer, slot as u64 * a, &self.arm_obs.buffer, 0, Some(a));
            enc.copy_buffer_to_buffer(&grip.buffer, slot as u64 * g, &self.state_in.buffer, g, Some(g));
        }
    }

    /// [`Probe::Pooled`], [`Probe::Feature`], [`Probe::LstmOut`].
    pub(crate) fn probe(&self, ctx: &GpuContext, probe: Probe) -> Result<Vec<f32>> {
        match probe {
            Probe::Pooled => ctx.read(&self.pooled),
            Probe::Feature => ctx.read(&self.feature),
            Probe::LstmOut => ctx.read(&self.lstm_out),
            other => Err(other.absent("the policy head")),
        }
    }

    /// Host half of the state embedding: relu(embed_gripper_state[(obs14 + 1) / 2]) into
    /// `grip` (d values). The index is `((obs[14] + 1) / 2)` cast to an integer (toward zero), as
    /// the authors do, clamped to {0, 1}.
    fn gripper_embedding(&mut self, gripper_obs: f32) {
        let idx = (((gripper_obs + 1.0) / 2.0) as i64).clamp(0, 1) as usize;
        self.grip.clear();
        self.grip.extend(self.w.grip_embed[idx * self.d..(idx + 1) * self.d].iter().map(|v| v.max(0.0)));
    }

    /// Pool the decoder's `t` hidden rows and add the state embedding into `feature`.
    pub(crate) fn record_feature(&self, plan: &mut PlanBuilder, hidden: &GpuTensor, t: usize) -> Result<()> {
        let d = self.d;
        ops::max_rows(plan, hidden, t, &self.pooled)?;
        ops::copy(plan, &self.pooled, 0, &self.feature, 0, d)?;
        ops::matmul(
            plan,
            self.arm_obs.mat(),
            1,
            &self.w.arm,
            MatView { t: &self.state_in, offset: 0, ld: 2 * d },
            Activation::Relu,
            false,
        )?;
        ops::matmul(plan, self.state_in.mat(), 1, &self.w.state, self.feature.mat(), Activation::None, true)
    }

    /// Store this step's first LSTM input product (`W_ih0 feature + b`) as entry `n - 1` of
    /// history 0 (`shift_from` = None), or, with a full history in buffer `shift_from`, the
    /// oldest entry dropped and this step's appended into the other buffer (`n` = window); run
    /// the LSTM over entries 0..n from a zero state, and the MLP heads. Every LSTM layer's gates
    /// and every hidden layer of the heads are scanned for NaN and Inf (`guard`: flag bits for the
    /// LSTM and the heads, and the flags), since the sigmoid, tanh and ReLU that follow would turn
    /// an infinity into a finite value.
    pub(crate) fn record_step(
        &self,
        plan: &mut PlanBuilder,
        n: usize,
        shift_from: Option<usize>,
        guard: (u32, u32, &GpuTensor),
    ) -> Result<()> {
        let c = &self.cfg;
        let (h, w) = (c.lstm_hidden, c.window);
        let g = 4 * h;
        if n == 0 || n > w || shift_from.is_some_and(|s| n != w || s > 1) {
            return Err(Error::shape("policy_head", format!("history step n={n} shift from {shift_from:?} (window {w})")));
        }
        let (lstm_bit, heads_bit, flags) = guard;
        let history = match shift_from {
            None => &self.history[0],
            Some(src) => {
                let dst = &self.history[1 - src];
                if w > 1 {
                    ops::copy(plan, &self.history[src], g, dst, 0, (w - 1) * g)?;
                }
                dst
            }
        };
        let Some(first) = self.w.lstm.first() else {
            return Err(Error::shape("policy_head", "an LSTM of no layers".to_string()));
        };
        ops::matmul(plan, self.feature.mat(), 1, &first.w_ih, MatView { t: history, offset: (n - 1) * g, ld: g }, Activation::None, false)?;
        let mut input = history;
        for (li, layer) in self.w.lstm.iter().enumerate() {
            let hout = &self.hout[li % 2];
            // The recurrence adds into `pre`: layer 0 works on a copy of the history's products.
            if li == 0 {
                ops::copy(plan, history, 0, &self.pre, 0, n * g)?;
            } else {
                ops::matmul(plan, input.mat(), n, &layer.w_ih, self.pre.mat(), Activation::None, false)?;
            }
            // Position 0 from a zero state; then each position's recurrent product with the cell
            // step fused where a row-vector kernel takes it.
            ops::lstm_cell(plan, &self.pre, 0, &self.c, hout, 0, true)?;
            for t in 1..n {
                let prev = MatView { t: hout, offset: (t - 1) * h, ld: h };
                let gates = MatView { t: &self.pre, offset: t * 4 * h, ld: 4 * h };
                ops::matmul_lstm(plan, prev, &layer.w_hh, gates, LstmCell { c: &self.c, h: hout, h_offset: t * h })?;
            }
            // Finite gates give a finite cell state and output (|c| grows by at most 1 per position).
            ops::check_finite(plan, &self.pre, 0, n * 4 * h, lstm_bit, flags)?;
            input = hout;
        }
        ops::copy(plan, input, (n - 1) * h, &self.lstm_out, 0, h)?;
        self.record_mlp(plan, &self.w.actions, Activation::Tanh, 0, heads_bit, flags)?;
        self.record_mlp(plan, &self.w.gripper, Activation::Sigmoid, ARM_DIMS, heads_bit, flags)
    }

    fn record_mlp(
        &self,
        plan: &mut PlanBuilder,
        layers: &[Linear],
        last_act: Activation,
        out_offset: usize,
        bit: u32,
        flags: &GpuTensor,
    ) -> Result<()> {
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
            if !last {
                ops::check_finite(plan, y.t, 0, l.n(), bit, flags)?;
            }
            x = y;
        }
        Ok(())
    }
}

/// A robot state's length ([`ROBOT_OBS_LEN`]) and values (finite).
pub(crate) fn check_state(robot_obs: &[f32]) -> Result<()> {
    if robot_obs.len() != ROBOT_OBS_LEN {
        return Err(Error::BadInput {
            what: "robot state".into(),
            message: format!("has {} values, expected {ROBOT_OBS_LEN}", robot_obs.len()),
        });
    }
    if let Some(i) = robot_obs.iter().position(|v| !v.is_finite()) {
        return Err(Error::BadInput { what: "robot state".into(), message: format!("value {i} is {}", robot_obs[i]) });
    }
    Ok(())
}
