"""The policy head (docs/model.md §7): the authors' ``DeterministicDecoder`` (``lm_head``).

Ported from liufanfanlff/RoboUniview ``robouniview/models/action_head.py`` (identical to
RoboFlamingo/RoboFlamingo ``robot_flamingo/models/action_head.py``), built by
``MPTFlamingo.__init__`` (robouniview_mpt.py) as ``DeterministicDecoder(in_features=d_model,
window_size=12, use_state=True, pooling='max', ...)`` with the defaults ``hidden_size=1024``,
``num_layers=4``, ``out_features=6``; the evaluation (robouniview/eval/eval_utils.py,
``ModelWrapper.step``) calls it with ``window_size`` set to 1, one step at a time.

* ``global_1d_pool = nn.AdaptiveMaxPool1d(1)``: max over all token positions of
  ``hidden_states[-1]``.
* ``state_tensor`` = the raw 15-d CALVIN ``robot_obs`` (float32): ``embed_arm_state`` =
  Linear(6, D) + ReLU on ``obs[:6]``; ``embed_gripper_state`` = Embedding(2, D) + ReLU on
  ``((obs[-1] + 1.0) / 2).long()`` (truncation toward zero, so -1 -> 0, +1 -> 1);
  ``embed_state`` = Linear(2D, D) on their concatenation [arm | gripper]; the result is *added*
  to the pooled vector.
* ``rnn = nn.LSTM(D, hidden, num_layers, batch_first=True, dropout=0.1)`` (dropout only in
  training). History rule, upstream code: append the feature to ``history_memory``; while it
  holds at most ``history_len`` (= window, 12) features, run one LSTM step from the carried
  ``hidden_state``; once it holds more, drop the oldest, set ``hidden_state = None`` and re-run
  the LSTM from zero over the 12 stored features (``hidden_state`` stays None). Both branches
  are the rule "output at step t = last output of the LSTM run from a zero state over the most
  recent min(t, 12) features" (``window_rule_output`` checks it).
* ``actions = MLPTanhHead`` (Linear-ReLU x3, Linear, Tanh; upstream widths hard-coded
  1024 -> 512 -> 256), ``gripper = MLPSigmoidHead`` (same, Sigmoid, 1 output). The evaluation
  maps the gripper to ``(p > 0.5 - 0.5) * 2`` = +1 / -1 and then casts the 7-d action to float16
  before it goes to the environment.
* ``reset()`` (``ModelWrapper.reset``): ``hidden_state = None``, ``history_memory = []``.

Parameter names (``lm_head.`` + these) are the authors': ``rnn.{weight_ih, weight_hh, bias_ih,
bias_hh}_l{0..L-1}``, ``actions.mlp.{0,2,4,6}``, ``gripper.mlp.{0,2,4,6}``,
``embed_arm_state.0``, ``embed_gripper_state.0``, ``embed_state``.
"""

import torch
from torch import nn


class MLPHead(nn.Module):
    """MLPTanhHead / MLPSigmoidHead with configurable widths (upstream: [1024, 512, 256])."""

    def __init__(self, hidden_size, output_size, widths, final):
        super().__init__()
        assert len(widths) == 3, "the authors' heads have three hidden layers (mlp.0, .2, .4, .6)"
        a, b, c = widths
        self.mlp = nn.Sequential(
            nn.Linear(hidden_size, a), nn.ReLU(),
            nn.Linear(a, b), nn.ReLU(),
            nn.Linear(b, c), nn.ReLU(),
            nn.Linear(c, output_size),
            final,
        )

    def forward(self, x):
        return self.mlp(x)


class PolicyHead(nn.Module):
    """cfg: the ``policy`` section (docs/weights.md); in_features: d_model."""

    def __init__(self, cfg, in_features):
        super().__init__()
        D, H = in_features, cfg["lstm_hidden"]
        state_in_dim = 7
        self.embed_arm_state = nn.Sequential(nn.Linear(state_in_dim - 1, D), nn.ReLU())
        self.embed_gripper_state = nn.Sequential(nn.Embedding(2, D), nn.ReLU())
        self.embed_state = nn.Linear(2 * D, D)
        self.window_size = 1  # as the evaluation sets it
        self.history_len = cfg["window"]
        self.rnn = nn.LSTM(input_size=D, hidden_size=H, num_layers=cfg["lstm_layers"],
                           bidirectional=False, batch_first=True, dropout=0.1)
        self.actions = MLPHead(H, 6, cfg["mlp"], nn.Tanh())
        self.gripper = MLPHead(H, 1, cfg["mlp"], nn.Sigmoid())
        self.global_1d_pool = nn.AdaptiveMaxPool1d(1)
        self.reset()

    def reset(self):
        self.hidden_state = None
        self.history_memory = []

    def feature(self, hidden, state_tensor):
        """hidden [B, T, D] (hidden_states[-1]); state_tensor [B, 15] float32.
        Returns (pooled [B, D], feature [B, 1, D])."""
        pooled = self.global_1d_pool(hidden.permute(0, 2, 1)).squeeze(-1)
        x = pooled.reshape(-1, self.window_size, pooled.shape[1])
        state_tensor = state_tensor.reshape(-1, self.window_size, state_tensor.shape[-1])
        arm = self.embed_arm_state(state_tensor[..., :6])
        arm = arm.view(-1, self.window_size, arm.shape[-1])
        grip_idx = ((state_tensor[..., -1] + 1.0) / 2).long()
        grip = self.embed_gripper_state(grip_idx)
        grip = grip.view(-1, self.window_size, grip.shape[-1])
        state = self.embed_state(torch.cat((arm, grip), dim=2))
        return pooled, x + state

    def step(self, hidden, state_tensor):
        """One control step, exactly the upstream branch structure. Returns a dict."""
        pooled, feat = self.feature(hidden, state_tensor)
        self.history_memory.append(feat)
        if len(self.history_memory) <= self.history_len:
            x, h_n = self.rnn(feat, self.hidden_state)
            self.hidden_state = h_n
            x = x[:, -1].unsqueeze(1)
            rerun = False
        else:
            for _ in range(len(self.history_memory) - self.history_len):
                self.history_memory.pop(0)
            assert len(self.history_memory) == self.history_len
            hist = torch.cat(self.history_memory, dim=1)
            self.hidden_state = None
            x, h_n = self.rnn(hist, self.hidden_state)
            x = x[:, -1].unsqueeze(1)
            rerun = True
        actions = self.actions(x)   # [B, 1, 6]
        prob = self.gripper(x)      # [B, 1, 1]
        grip = ((prob > 0.5).to(actions.dtype) - 0.5) * 2
        return {
            "pooled": pooled,
            "feature": feat[:, 0],
            "lstm_out": x[:, 0],
            "pose": actions[:, 0],
            "gripper_prob": prob[:, 0],
            "action": torch.cat([actions, grip], dim=2)[:, 0],
            "rerun": rerun,
        }

    def window_rule_output(self, features):
        """The one-rule form: features [t, D] of the current subtask so far -> the last output
        of the LSTM run from a zero state over the most recent min(t, window) of them."""
        w = features[-self.history_len:]
        x, _ = self.rnn(w[None], None)
        return x[0, -1]
