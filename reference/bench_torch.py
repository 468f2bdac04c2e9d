#!/usr/bin/env python3
"""PyTorch baseline timings for the robouniview engine (CPU by default, or CUDA).

    python reference/bench_torch.py [--model paper|tiny] --stage vit[,uvformer,...|all]
                                    [--steps 5] [--warmup 1] [--threads N] [--json]
                                    [--device cpu|cuda] [--autocast fp16|bf16]
    python reference/bench_torch.py --matmul 257x1024x4096 [--json]
    python reference/bench_torch.py --model tiny --check-episode

Times, in PyTorch on the CPU (fp32, ``torch.no_grad``, random init, no pretrained weights), the
stages the Rust engine reports (``robouniview bench``; ``crates/robouniview-cli/src/bench.rs``, ``crates/robouniview/src/policy.rs``),
built from the reference modules in ``robouniview_ref/`` (the authors' code, ported) and
open_clip's ``VisionTransformer``:

``preprocess``  both uint8 images (200x200 static, 84x84 gripper) -> Pillow bicubic resize to
                S x S -> [0, 1] -> mean/std normalisation (docs/model.md §1)
``cameras``     the UVFormer reference points and valid_weight from the two calibrations
                (float64 numpy, docs/model.md §3)
``vit``         the ViT of both images as a batch of 2, normalized images -> the last block's
                tokens before ``ln_post`` (docs/model.md §2)
``uvformer``    UVFormer (cosFormer + MSDeformAttn layers) / valid_weight, + sine position
                (a constant, computed once), alignment layer -> 400 media tokens (docs/model.md §4)
``gripper``     gripper tokens + PETR embedding (a constant of the intrinsics, computed once)
                -> perceiver resampler -> 64 media tokens (docs/model.md §5)
``decoder``     token ids -> ``wte`` -> the layers - 1 (gated cross-attention + MPT block) layers
                the policy reads (``hidden_layers`` = before_last: hidden_states[-1]) (docs/model.md §6)
``head``        max-pool over the prompt + robot-state embedding (docs/model.md §7; the engine's ``head``)
``lstm``        the LSTM from a zero state over the 12-step history, and both MLP heads (docs/model.md §7;
                the engine's ``lstm`` stage); ``--stage head`` reports ``head`` and ``lstm``
``step``        one whole control step: uint8 images + calibrations + robot_obs + token ids ->
                the 7-value action, all of the above chained

``--stage`` takes a comma list (and may be repeated); ``all`` is every stage and the step. Each
stage is timed alone, ``--warmup`` untimed runs then ``--steps`` timed runs (median, p90).

Fixed inputs: CALVIN's static camera and the engine's example gripper camera (both from
``make_fixtures.SCENES["seen"]``), synthetic images, ``robot_obs`` zeros with obs[14] = +1 (as
``robouniview bench``), and a 10-token prompt: the tiny tokenizer's ids of "push the pink block
to the left" (the engine's benchmark instruction), whose ``<image>`` / ``<|endofchunk|>`` ids
are mapped to 50278 / 50277 for the paper vocabulary. The LSTM runs in steady state with a full
history: ``lstm`` and ``step`` run it from a zero state over 12 features, which is what the
engine (and the authors' ``DeterministicDecoder``) does from the 13th step of a subtask on.

``--model paper`` (default) builds the paper configuration once and reuses it for every stage:
ViT-L/14 (304 M parameters), UVFormer / PETR / perceiver (~90 M), the 23 decoder layers that
run (~2.0 G, plus ``wte`` 103 M; the unused 24th layer and ``ln_f`` are not built, as the engine
does not load them) and the policy head (~50 M): about 10 GB of f32. Only the parts the chosen
stages need are built (``--stage vit`` builds only the ViT, 1.2 GB). ``--model tiny`` is the
tiny configuration of docs/weights.md. ``--check-episode`` (tiny only) loads the committed
``tests/fixtures/policy_tiny.safetensors`` weights and checks that the step function reproduces
``episode_tiny.safetensors`` (all 20 steps, the 12-step window included).

``--matmul MxKxN`` times ``x[M,K] @ w[K,N]`` and reports GFLOP/s = 2*M*N*K / t (median).

``--device cuda`` builds the same modules on the CPU (same seeds, same constants), moves them
to the GPU and times each stage with ``torch.cuda.synchronize()`` before and after it, so
``median_ms`` is the wall-clock time of the whole stage (host work, uploads and kernels), as the
engine measures it; ``gpu_median_ms`` is the same interval measured with CUDA events. Host
parts stay on the host: Pillow resizing and the reference points run on the CPU and their
results are uploaded inside the stage; the step ends with the action copied back. fp32 on
CUDA means IEEE fp32 (TF32 is switched off for matmuls and convolutions); ``--autocast fp16``
(or ``bf16``) runs the stages under ``torch.autocast`` (CUDA only; with random weights the
fp16 action may be inaccurate, the timing stands). Without a usable GPU ``--device cuda``
stops with an error that says why.

With ``--json`` one JSON object is printed (progress goes to stderr):
``{"framework": "pytorch", "torch": ..., "threads": n, "device": "cpu"|"cuda", "dtype": "fp32",
   "model": "paper", "stages": {"vit": {"median_ms": .., "p90_ms": .., "steps": n}, ...},
   "gflops": float or null, "peak_rss_mb": ..}`` plus ``build_s``, ``wall_s``, ``load_average``
(1-minute, at start and end: other processes skew the timings), ``prompt_tokens``, ``history``
and ``notes``; ``"matmul": {"shape": [M, K, N], "median_ms": ..}`` when --matmul is given.
``dtype`` is ``"fp32"``, ``"fp16-autocast"`` or ``"bf16-autocast"``. On CUDA every timing also
has ``gpu_median_ms``, and the object has ``gpu`` (the device name), ``cuda`` (torch's CUDA
version) and ``cuda_peak_mb`` (``torch.cuda.max_memory_allocated``).

Where the computation differs from the engine's (same results, other work):
* ``uvformer`` runs the authors' modules: ``value_proj`` over the value sequence repeated once
  per z anchor (2560 rows; the engine projects the 512 distinct rows once) and the pure-PyTorch
  ``ms_deform_attn_core_pytorch`` (one ``grid_sample`` per level and head batch, stack, cat)
  in place of the CUDA op.
* The engine gathers the prompt embeddings and the gripper-state embedding on the host (its
  ``text`` part); here ``wte`` is in ``decoder`` and the embedding in ``head``. There is no
  tokenizer in the step: it takes token ids.
* The engine's own ``bench`` does not reset the policy and starts with an empty history, so its
  ``lstm`` reaches the steady state only after 12 steps (warm-up included).
"""

import argparse
import contextlib
import json
import os
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parent

PAPER_VISION = dict(image_size=224, patch_size=14, width=1024, layers=24, heads=16, mlp_dim=4096)
TINY_VISION = dict(image_size=56, patch_size=14, width=64, layers=2, heads=4, mlp_dim=256)
MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)
GRID = dict(z_anchors=5, grid=[20, 20], pc_range=[-0.5, -0.5, 0.3, 0.5, 0.5, 0.8], voxel=[0.05, 0.05, 0.1])
PETR_COMMON = dict(depths=[0.05, 0.1, 0.15, 0.2], range=[-0.2, -0.2, -0.05, 0.2, 0.2, 0.3])

# docs/weights.md: every field's paper value, and the tiny test configuration.
CONFIGS = {
    "paper": {
        "vision": PAPER_VISION,
        "uvformer": dict(layers=2, heads=8, points=4, **GRID),
        "petr": dict(hidden=4096, **PETR_COMMON),
        "perceiver": dict(layers=6, heads=8, dim_head=64, latents=64, ff_mult=4),
        "decoder": dict(d_model=2048, heads=16, layers=24, mlp_ratio=4, vocab=50280, alibi_bias_max=8,
                        ln_eps=1e-5, cross_heads=8, cross_dim_head=64, cross_ff_mult=4,
                        hidden_layers="before_last"),
        "policy": dict(lstm_hidden=1024, lstm_layers=4, window=12, mlp=[1024, 512, 256]),
        "media_token_id": 50278,
    },
    "tiny": {
        "vision": TINY_VISION,
        "uvformer": dict(layers=2, heads=4, points=4, **GRID),
        "petr": dict(hidden=256, **PETR_COMMON),
        "perceiver": dict(layers=2, heads=2, dim_head=32, latents=64, ff_mult=4),
        "decoder": dict(d_model=64, heads=4, layers=3, mlp_ratio=4, vocab=483, alibi_bias_max=8,
                        ln_eps=1e-5, cross_heads=2, cross_dim_head=16, cross_ff_mult=4,
                        hidden_layers="before_last"),
        "policy": dict(lstm_hidden=32, lstm_layers=4, window=12, mlp=[32, 16, 8]),
        "media_token_id": 481,
    },
}
CAMERA_SIZES = {"static": (200, 200), "gripper": (84, 84)}  # (width, height)
PETR_FOV = 75.0  # hard-coded in the authors' PETR (cam(..., 84, 84, 75))

# "<image>push the pink block to the left<|endofchunk|><|endoftext|>" with
# weights/tokenizer_tiny.json (the tokenizer robouniview bench uses with synthetic weights).
PROMPT_TINY = [481, 288, 259, 305, 264, 267, 259, 297, 480, 0]
PROMPT_PAPER = [50278, 288, 259, 305, 264, 267, 259, 297, 50277, 0]

AUTOCAST = {"fp16": torch.float16, "bf16": torch.bfloat16}  # --autocast (CUDA only)
STAGES = ["preprocess", "cameras", "vit", "uvformer", "gripper", "decoder", "head", "lstm", "step"]
NOTES = [
    "step: uint8 images (200x200, 84x84) + calibrations + robot_obs + 10 prompt token ids -> "
    "7-value action, including Pillow resize + normalize and the reference points",
    "LSTM in steady state: history full (12 features), the LSTM re-run from a zero state over 12 "
    "features, as the engine does from step 13 of a subtask on",
    "decoder: layers - 1 (gated cross-attention + MPT block) layers (hidden_states[-1]); the "
    "24th layer and ln_f are neither built nor run",
    "constants computed once, not per step: PETR position embedding, UVFormer sine position",
]


def percentile(xs, q):
    return float(np.percentile(np.asarray(xs, dtype=np.float64), q))


def time_it(fn, steps, warmup, device="cpu"):
    if device == "cuda":
        return time_it_cuda(fn, steps, warmup)
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "p90_ms": percentile(times, 90), "steps": steps}


def time_it_cuda(fn, steps, warmup):
    """Kernels run asynchronously: synchronize before (nothing earlier is counted) and after
    (everything the stage launched is). CUDA events give the GPU's view of the same interval."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    times, gpu = [], []
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    for _ in range(steps):
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        start.record()
        fn()
        end.record()
        torch.cuda.synchronize()
        times.append((time.perf_counter() - t0) * 1e3)
        gpu.append(start.elapsed_time(end))
    return {"median_ms": statistics.median(times), "p90_ms": percentile(times, 90), "steps": steps,
            "gpu_median_ms": statistics.median(gpu)}


def cuda_unavailable_reason():
    """None when --device cuda can run, else why not (in words)."""
    if torch.version.cuda is None:
        return f"this torch ({torch.__version__}) is built without CUDA"
    if not torch.cuda.is_available():
        return (f"torch {torch.__version__} (CUDA {torch.version.cuda}) finds no usable GPU: "
                f"no device, no driver, or CUDA_VISIBLE_DEVICES hides it")
    return None


def strict_fp32():
    """fp32 means IEEE fp32 on CUDA too: no TF32 in matmuls or cuDNN convolutions (cuDNN's
    default is TF32; the ViT's patch embedding is a convolution)."""
    if hasattr(torch.backends.cuda.matmul, "fp32_precision"):  # torch >= 2.9
        torch.backends.cuda.matmul.fp32_precision = "ieee"
        torch.backends.cudnn.conv.fp32_precision = "ieee"
        if hasattr(torch.backends.cudnn, "rnn"):
            torch.backends.cudnn.rnn.fp32_precision = "ieee"
    else:
        torch.backends.cuda.matmul.allow_tf32 = False
        torch.backends.cudnn.allow_tf32 = False


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def build_vit(cfg):
    from open_clip.transformer import QuickGELU, VisionTransformer

    torch.manual_seed(0)
    model = VisionTransformer(
        image_size=cfg["image_size"],
        patch_size=cfg["patch_size"],
        width=cfg["width"],
        layers=cfg["layers"],
        heads=cfg["heads"],
        mlp_ratio=cfg["mlp_dim"] / cfg["width"],
        act_layer=QuickGELU,
        output_tokens=True,
    )
    return model.eval()


@torch.no_grad()
def vit_tokens(model, x):
    """conv1 -> flatten -> class token -> + positions -> ln_pre -> blocks; tokens 1.. before
    ln_post (the same path reference/make_fixtures.py checks against open_clip's forward)."""
    B = x.shape[0]
    t = model.conv1(x)
    t = t.reshape(B, t.shape[1], -1).permute(0, 2, 1)
    cls = model.class_embedding.reshape(1, 1, -1).expand(B, -1, -1)
    t = model.ln_pre(torch.cat([cls, t], dim=1) + model.positional_embedding)
    if getattr(model.transformer, "batch_first", True):
        t = model.transformer(t)
    else:  # open_clip <= 2.2x runs the transformer sequence-first
        t = model.transformer(t.permute(1, 0, 2)).permute(1, 0, 2)
    return t[:, 1:]


def parse_mkn(s):
    try:
        m, k, n = (int(v) for v in s.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected MxKxN, got {s!r}")
    return m, k, n


# --------------------------------------------------------------------------------------------
# The model after the ViT, from the reference modules
# --------------------------------------------------------------------------------------------
def _ref_modules():
    sys.path.insert(0, str(HERE))
    import make_fixtures as mf  # noqa: E402  (Pillow resize, normalisation, cameras, images)
    from robouniview_ref import camera  # noqa: E402
    from robouniview_ref import decoder as dec  # noqa: E402
    from robouniview_ref import policy as pol  # noqa: E402
    from robouniview_ref.fusion import VisionFusion  # noqa: E402
    return mf, camera, dec, pol, VisionFusion


class Model:
    """The pieces of one configuration, built on demand (once) and shared by every stage.
    Built on the CPU (the constants need numpy); ``to_device`` then moves them to ``device``."""

    def __init__(self, name, log, device="cpu"):
        self.name, self.cfg, self.log, self.device = name, CONFIGS[name], log, device
        self.mf, self.camera, self.dec, self.pol, self._VisionFusion = _ref_modules()
        self.vit = self.fusion = self.lang = self.head = None
        self.build_s = 0.0
        uv = self.cfg["uvformer"]
        self.uv_grid = self.camera.create_uv_grid(self.camera.uv_range_from_pc_range(uv["pc_range"]), uv["voxel"])
        self.petr_view = self.camera.view_matrix_from_extrinsic(np.eye(4))  # identity pose (README)

    def _timed(self, what, fn):
        t0 = time.perf_counter()
        fn()
        dt = time.perf_counter() - t0
        self.build_s += dt
        self.log(f"  built {what} in {dt:.1f} s (peak RSS {peak_rss_mb():.0f} MB)")

    def need_vit(self):
        if self.vit is None:
            def f():
                self.vit = build_vit(self.cfg["vision"])
            self._timed(f"ViT {self.cfg['vision']}", f)
            self.log(f"    ViT: {self.n_params(self.vit) / 1e6:.1f} M parameters")

    def need_fusion(self):
        if self.fusion is None:
            c = self.cfg
            C = c["vision"]["width"]

            def f():
                torch.manual_seed(1)
                self.fusion = self._VisionFusion(C, c["uvformer"], c["petr"], c["perceiver"]).eval()
                with torch.no_grad():
                    G = c["vision"]["image_size"] // c["vision"]["patch_size"]
                    X, Y = c["uvformer"]["grid"]
                    fu = self.fusion
                    # Constants of the model (the engine computes them at load): the UVFormer's sine
                    # position [Q, C] and the PETR embedding [G*G, C] of the gripper intrinsics.
                    self.sine_pos = fu.position_embedding(torch.zeros(1, C, X, Y)).flatten(2).transpose(1, 2)[0]
                    dummy = torch.zeros(1, C, G, G)
                    gpos = fu.position_embedding(dummy)
                    h, w = CAMERA_SIZES["gripper"][1], CAMERA_SIZES["gripper"][0]
                    pe = fu.petr(dummy, [self.petr_view], gpos, h, w, PETR_FOV)
                    self.petr_pe = pe.flatten(2).transpose(1, 2)[0].contiguous()
            self._timed("UVFormer + alignment layer + PETR + perceiver", f)
            self.log(f"    vision fusion: {self.n_params(self.fusion) / 1e6:.1f} M parameters")

    def need_lang(self):
        if self.lang is None:
            c = self.cfg
            dc = dict(c["decoder"])
            # Only the layers that run are built (before_last: layers - 1; the engine loads only
            # those too). final_norm would run all of them and ln_f.
            self.run_layers = dc["layers"] - 1 if dc["hidden_layers"] == "before_last" else dc["layers"]
            dc_built = dict(dc, layers=self.run_layers)

            def f():
                torch.manual_seed(2)
                self.lang = self.dec.FlamingoMPT(dc_built, c["vision"]["width"], c["media_token_id"]).eval()
                self.head = self.pol.PolicyHead(c["policy"], dc["d_model"]).eval()
                with torch.no_grad():
                    # Upstream initialises the gates to 0 (tanh 0 = 0: the media would not reach
                    # the text); nonzero gates change no cost, only make the action depend on them.
                    for layer in self.lang.gated_cross_attn_layers:
                        layer.attn_gate.fill_(0.5)
                        layer.ff_gate.fill_(0.5)
            self._timed(f"decoder ({self.run_layers} of {dc['layers']} layers) + policy head", f)
            self.log(f"    decoder: {self.n_params(self.lang) / 1e6:.1f} M parameters "
                     f"(open-flamingo {self.lang.open_flamingo_version or 'not installed: port'}), "
                     f"policy head: {self.n_params(self.head) / 1e6:.1f} M")

    @staticmethod
    def n_params(m):
        return sum(p.numel() for p in m.parameters()) if m is not None else 0

    def to_device(self):
        """Move what is built, modules and constants, to ``self.device`` (a no-op on the CPU)."""
        for attr in ("vit", "fusion", "lang", "head"):
            if getattr(self, attr) is not None:
                getattr(self, attr).to(self.device)
        if self.fusion is not None:
            self.sine_pos = self.sine_pos.to(self.device)
            self.petr_pe = self.petr_pe.to(self.device)

    # ---- stages -----------------------------------------------------------------------------
    def preprocess(self, rgb_static, rgb_gripper):
        S = self.cfg["vision"]["image_size"]
        mf = self.mf
        return torch.stack([mf.normalize(mf.pil_resize(rgb_static, S, S), MEAN, STD),
                            mf.normalize(mf.pil_resize(rgb_gripper, S, S), MEAN, STD)]).to(self.device)

    def cameras(self, cams):
        rp = self.camera.reference_points(cams, self.uv_grid)
        return (torch.from_numpy(rp["ref"]).float().to(self.device),
                torch.from_numpy(rp["valid_weight"]).to(self.device))

    @torch.no_grad()
    def uvformer(self, tokens, ref32, vw):
        """VisionFusion.forward's unified-view half, with the sine position precomputed."""
        fu = self.fusion
        C = tokens.shape[-1]
        G = int(round(tokens.shape[1] ** 0.5))
        X, Y = self.cfg["uvformer"]["grid"]
        vs = tokens[0].T.reshape(1, C, G, G)
        vg = tokens[1].T.reshape(1, C, G, G)
        hs = fu.uvformer([vs, vg], ref32[None], vw.reshape(1, -1, 1))
        uv_feat = hs.permute(0, 2, 1).reshape(1, C, X, Y)
        return fu.alignment_layer(uv_feat.flatten(2).transpose(1, 2) + self.sine_pos)[0]

    @torch.no_grad()
    def gripper(self, tokens):
        P, C = tokens.shape[1], tokens.shape[2]
        g = tokens[1] + self.petr_pe
        return self.fusion.perceiver(g.reshape(1, 1, 1, P, C))[0, 0]

    @torch.no_grad()
    def decoder(self, ids, media):
        """FlamingoMPT.forward up to hidden_states[-1]: the built layers are exactly those run."""
        lang = self.lang
        mask = torch.ones_like(ids, dtype=torch.bool)
        media_locations = ids == lang.media_token_id
        x = lang.transformer["wte"](ids)
        attn_bias = lang.attn_bias(mask, x.dtype, x.device)
        m = media[None, None]
        for xattn, block in zip(lang.gated_cross_attn_layers, lang.transformer["blocks"]):
            x = xattn(x, m, media_locations=media_locations, use_cached_media=False)
            x = block(x, attn_bias=attn_bias, is_causal=True)
        if self.cfg["decoder"]["hidden_layers"] == "final_norm":
            x = lang.transformer["ln_f"](x)
        return x

    @torch.no_grad()
    def feature(self, hidden, state):
        """DeterministicDecoder: max-pool + state embedding -> [1, 1, D]."""
        return self.head.feature(hidden, state)[1]

    @torch.no_grad()
    def lstm(self, history):
        """The LSTM from a zero state over the stored features, last output, both heads."""
        hd = self.head
        x, _ = hd.rnn(torch.cat(history, dim=1), None)
        x = x[:, -1:]
        actions = hd.actions(x)
        prob = hd.gripper(x)
        grip = ((prob > 0.5).to(actions.dtype) - 0.5) * 2
        return torch.cat([actions, grip], dim=2)[0, 0], prob[0, 0, 0]

    @torch.no_grad()
    def step(self, rgb_static, rgb_gripper, cams, robot_obs, ids, history):
        """One control step; ``history`` (list of [1, 1, D] features) is updated in place."""
        x = self.preprocess(rgb_static, rgb_gripper)
        tokens = vit_tokens(self.vit, x)
        ref32, vw = self.cameras(cams)
        media = torch.cat([self.uvformer(tokens, ref32, vw), self.gripper(tokens)], 0)
        hidden = self.decoder(ids, media)
        history.append(self.feature(hidden, torch.from_numpy(robot_obs)[None].to(self.device)))
        del history[:-self.cfg["policy"]["window"]]
        action, prob = self.lstm(history)
        return action, prob, media


def bench_inputs(m):
    """Synthetic images, the seen-scene calibrations, robot_obs, prompt ids."""
    mf = m.mf
    rs = np.random.RandomState(0)
    (ws, hs), (wg, hg) = CAMERA_SIZES["static"], CAMERA_SIZES["gripper"]
    rgb_static = mf.natural_image(rs, hs, ws)
    rgb_gripper = mf.natural_image(rs, hg, wg)
    cams = mf.scene_cameras(mf.SCENES["seen"])
    robot_obs = np.zeros(15, np.float32)
    robot_obs[14] = 1.0
    ids = torch.tensor([PROMPT_PAPER if m.name == "paper" else PROMPT_TINY], dtype=torch.long, device=m.device)
    return rgb_static, rgb_gripper, cams, robot_obs, ids


def run_stages(m, stages, args, log):
    want = set(stages)
    if want & {"vit", "uvformer", "gripper", "step"}:
        m.need_vit()
    if want & {"uvformer", "gripper", "step"}:
        m.need_fusion()
    if want & {"decoder", "head", "lstm", "step"}:
        m.need_lang()
    m.to_device()
    dev = m.device
    cfg = m.cfg
    C, S = cfg["vision"]["width"], cfg["vision"]["image_size"]
    G = S // cfg["vision"]["patch_size"]
    D, W = cfg["decoder"]["d_model"], cfg["policy"]["window"]
    rgb_static, rgb_gripper, cams, robot_obs, ids = bench_inputs(m)
    state = torch.from_numpy(robot_obs)[None].to(dev)
    g = torch.Generator().manual_seed(0)  # CPU random numbers, moved: the same on every device

    # Inputs of each stage: what the previous stages compute, where they are built.
    with torch.no_grad():
        x = m.preprocess(rgb_static, rgb_gripper)
        ref32, vw = m.cameras(cams)
        tokens = vit_tokens(m.vit, x) if m.vit is not None else torch.randn(2, G * G, C, generator=g).to(dev)
        Q = cfg["uvformer"]["grid"][0] * cfg["uvformer"]["grid"][1]
        media = (torch.cat([m.uvformer(tokens, ref32, vw), m.gripper(tokens)], 0) if m.fusion is not None
                 else torch.randn(Q + cfg["perceiver"]["latents"], C, generator=g).to(dev))
        if m.lang is not None:
            hidden = m.decoder(ids, media)
            feat = m.feature(hidden, state)
            history = [feat + 0.01 * torch.randn(feat.shape, generator=g).to(dev) for _ in range(W - 1)] + [feat]
    assert tokens.shape == (2, G * G, C), tokens.shape
    assert media.shape == (Q + cfg["perceiver"]["latents"], C), media.shape

    result = {}
    for name in [s for s in STAGES if s in want]:
        if name == "preprocess":
            fn = lambda: m.preprocess(rgb_static, rgb_gripper)  # noqa: E731
        elif name == "cameras":
            fn = lambda: m.cameras(cams)  # noqa: E731
        elif name == "vit":
            fn = lambda: vit_tokens(m.vit, x)  # noqa: E731
        elif name == "uvformer":
            fn = lambda: m.uvformer(tokens, ref32, vw)  # noqa: E731
        elif name == "gripper":
            fn = lambda: m.gripper(tokens)  # noqa: E731
        elif name == "decoder":
            fn = lambda: m.decoder(ids, media)  # noqa: E731
        elif name == "head":
            fn = lambda: m.feature(hidden, state)  # noqa: E731
        elif name == "lstm":
            assert len(history) == W
            fn = lambda: m.lstm(history)  # noqa: E731
        elif name == "step":
            hist = list(history[:-1])  # W - 1 stored: each step appends one, so the LSTM runs over W

            def fn():
                action, _, _ = m.step(rgb_static, rgb_gripper, cams, robot_obs, ids, hist)
                assert len(hist) == W
                # The engine's step ends with the action on the host; on the CPU it is there.
                return action.cpu() if dev == "cuda" else action
        r = time_it(fn, args.steps, args.warmup, dev)
        result[name] = r
        gpu = f"   gpu {r['gpu_median_ms']:10.2f} ms" if "gpu_median_ms" in r else ""
        log(f"{name:<10} median {r['median_ms']:10.2f} ms   p90 {r['p90_ms']:10.2f} ms{gpu}   "
            f"({r['steps']} steps, peak RSS {peak_rss_mb():.0f} MB)")
        if name == "step":
            with torch.no_grad():
                action, prob, _ = m.step(rgb_static, rgb_gripper, cams, robot_obs, ids, hist)
            finite = bool(torch.isfinite(action).all() and torch.isfinite(prob))
            if args.autocast is None:
                assert finite, action
            elif not finite:  # reduced precision on random weights: the timing stands
                log(f"           WARNING: non-finite action under {args.autocast} autocast")
            log(f"           action {[round(float(v), 4) for v in action]} (gripper p {float(prob):.4f}; "
                f"random weights)")
    return result


# --------------------------------------------------------------------------------------------
# --check-episode: the tiny fixture's weights, step 0 of the recorded episode
# --------------------------------------------------------------------------------------------
def check_episode(m, log):
    from safetensors import safe_open

    fx = REPO_ROOT / "tests" / "fixtures"
    with safe_open(str(fx / "policy_tiny.safetensors"), framework="pt") as f:
        w = {k: f.get_tensor(k) for k in f.keys()}
        conf = json.loads(f.metadata()["robouniview.config"])
    with safe_open(str(fx / "episode_tiny.safetensors"), framework="numpy") as f:
        ep = {k: f.get_tensor(k) for k in f.keys()}
    for sec in ("uvformer", "petr", "perceiver", "decoder", "policy"):
        for k, v in m.cfg[sec].items():
            assert conf[sec][k] == v, (sec, k, conf[sec][k], v)
    m.need_vit()
    m.need_fusion()
    m.need_lang()
    pre = "vision_encoder.visual."
    m.vit.load_state_dict({k[len(pre):]: v for k, v in w.items() if k.startswith(pre)})
    fkeys = set(m.fusion.state_dict())
    m.fusion.load_state_dict({k: v for k, v in w.items() if k in fkeys})
    assert all(k in fkeys for k in w if k.split(".")[0] in ("uvformer", "alignment_layer", "petr", "perceiver"))
    lw = {k[len("lang_encoder."):]: v for k, v in w.items() if k.startswith("lang_encoder.")}
    missing, unexpected = m.lang.load_state_dict(lw, strict=False)
    L = m.run_layers
    assert not missing, missing
    assert all(k.startswith((f"transformer.blocks.{L}.", f"gated_cross_attn_layers.{L}.", "transformer.ln_f"))
               for k in unexpected), unexpected
    m.head.load_state_dict({k[len("lm_head."):]: v for k, v in w.items() if k.startswith("lm_head.")})
    # The constants depend on the weights: recompute them.
    with torch.no_grad():
        C = m.cfg["vision"]["width"]
        G = m.cfg["vision"]["image_size"] // m.cfg["vision"]["patch_size"]
        dummy = torch.zeros(1, C, G, G)
        pe = m.fusion.petr(dummy, [m.petr_view], m.fusion.position_embedding(dummy), 84, 84, PETR_FOV)
        m.petr_pe = pe.flatten(2).transpose(1, 2)[0].contiguous()
    m.to_device()

    def err(a, b):
        a, b = torch.as_tensor(a).cpu().double(), torch.as_tensor(b).double()
        return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))

    n_steps = int(ep["input.steps"][0])
    e_media = e_action = e_prob = 0.0
    hist, t, max_t, grip_ok = [], 0, 0, True
    for s in range(n_steps):
        p, q = f"input.step.{s}.", f"expected.step.{s}."
        cams = []
        for name in ("static", "gripper"):
            wd, ht = CAMERA_SIZES[name]
            cams.append({"name": name, "E": ep[p + f"calib.{name}.extrinsic"],
                         "K": ep[p + f"calib.{name}.intrinsic"], "width": wd, "height": ht})
        if ep[p + "reset"][0]:
            hist, t = [], 0
        t += 1
        max_t = max(max_t, t)
        ids = torch.from_numpy(ep[q + "token_ids"].astype(np.int64))[None].to(m.device)
        action, prob, media = m.step(ep[p + "rgb_static"], ep[p + "rgb_gripper"], cams, ep[p + "robot_obs"], ids, hist)
        if q + "media" in ep:
            e_media = max(e_media, err(media, ep[q + "media"]))
        e_action = max(e_action, err(action[:6], ep[q + "action"][:6]))
        e_prob = max(e_prob, err(prob, ep[q + "gripper_prob"][0]))
        grip_ok &= float(action[6]) == float(ep[q + "action"][6])
        if s == 0:
            log(f"  step 0 action   {[round(float(v), 6) for v in action]}")
            log(f"  step 0 expected {[round(float(v), 6) for v in ep[q + 'action']]}")
    log(f"episode_tiny, {n_steps} steps (resets included, up to t = {max_t}: the 12-step window "
        f"exercised), policy_tiny weights: max rel err media {e_media:.1e}, arm action {e_action:.1e}, "
        f"gripper prob {e_prob:.1e}, gripper decisions {'equal' if grip_ok else 'DIFFER'}")
    ok = e_media < 1e-4 and e_action < 1e-4 and e_prob < 1e-4 and grip_ok
    log("  OK" if ok else "  MISMATCH")
    return ok, {"media": e_media, "action": e_action, "gripper_prob": e_prob}


def parse_stages(values, ap):
    out = []
    for v in values:
        for s in v.split(","):
            s = s.strip()
            if not s:
                continue
            if s == "all":
                out.extend(STAGES)
            elif s == "head":
                out.extend(["head", "lstm"])
            elif s in STAGES:
                out.append(s)
            else:
                ap.error(f"unknown stage {s!r} (known: {', '.join(STAGES)}, all)")
    return [s for s in STAGES if s in out]


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage", action="append", default=[],
                    help=f"stages to time, comma list, may be repeated: {', '.join(STAGES)}, all")
    ap.add_argument("--model", choices=sorted(CONFIGS), default="paper")
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    ap.add_argument("--matmul", type=parse_mkn, default=None, metavar="MxKxN")
    ap.add_argument("--check-episode", action="store_true",
                    help="(tiny) check the step against tests/fixtures/episode_tiny.safetensors")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                    help="where the modules run (default cpu); cuda times with torch.cuda.synchronize")
    ap.add_argument("--autocast", choices=sorted(AUTOCAST), default=None,
                    help="(cuda) run under torch.autocast with this dtype instead of fp32")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    stages = parse_stages(args.stage, ap)
    if not stages and args.matmul is None and not args.check_episode:
        ap.error("nothing to do: give --stage STAGE[,STAGE..]|all, --matmul MxKxN or --check-episode")
    if args.check_episode and args.model != "tiny":
        ap.error("--check-episode needs --model tiny")
    if args.steps < 1 or args.warmup < 0:
        ap.error("--steps must be >= 1 and --warmup >= 0")
    if args.autocast is not None and args.device != "cuda":
        ap.error("--autocast needs --device cuda (the CPU baseline is fp32)")
    if args.autocast is not None and args.check_episode:
        ap.error("--check-episode checks fp32 results to 1e-4: not with --autocast")
    if args.device == "cuda":
        why = cuda_unavailable_reason()
        if why is not None:
            ap.error(f"--device cuda: {why}")
        strict_fp32()

    t_start = time.perf_counter()
    load_start = os.getloadavg()[0]  # other processes on the machine skew CPU timings
    # Pillow's arrays are read-only; make_fixtures.normalize only reads them.
    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print

    result = {
        "framework": "pytorch",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "device": args.device,
        "dtype": "fp32" if args.autocast is None else f"{args.autocast}-autocast",
        "model": args.model,
        "stages": {},
        "gflops": None,
    }
    if args.device == "cuda":
        result["gpu"] = torch.cuda.get_device_name()
        result["cuda"] = torch.version.cuda
        log(f"device: {result['gpu']} (CUDA {result['cuda']}), {result['dtype']}")
    # Every timed call runs inside this (a no-op for fp32).
    precision = (torch.autocast(device_type="cuda", dtype=AUTOCAST[args.autocast]) if args.autocast is not None
                 else contextlib.nullcontext())

    if args.matmul is not None:
        m, k, n = args.matmul
        g = torch.Generator().manual_seed(0)
        x = torch.randn(m, k, generator=g).to(args.device)
        w = torch.randn(k, n, generator=g).to(args.device)
        with torch.no_grad(), precision:
            r = time_it(lambda: x @ w, args.steps, args.warmup, args.device)
        result["gflops"] = 2.0 * m * n * k / (r["median_ms"] * 1e-3) / 1e9
        result["matmul"] = {"shape": [m, k, n], "median_ms": r["median_ms"]}
        if "gpu_median_ms" in r:
            result["matmul"]["gpu_median_ms"] = r["gpu_median_ms"]
        log(f"matmul [{m},{k}] @ [{k},{n}]: median {r['median_ms']:.2f} ms, "
            f"p90 {r['p90_ms']:.2f} ms -> {result['gflops']:.1f} GFLOP/s")

    if args.check_episode:
        ok, errs = check_episode(Model("tiny", log, args.device), log)
        result["check_episode"] = dict(errs, ok=ok)
        if not ok:
            if args.json:
                print(json.dumps(result))
            return 1

    if stages:
        log(f"model {args.model}: {json.dumps({k: v for k, v in CONFIGS[args.model].items()})}")
        log(f"torch {torch.__version__}, {result['threads']} threads, load average {load_start:.2f}; "
            f"{args.device}, {result['dtype']}; --steps {args.steps} --warmup {args.warmup}")
        for n_ in NOTES:
            log(f"  note: {n_}")
        model = Model(args.model, log, args.device)
        with precision:
            result["stages"] = run_stages(model, stages, args, log)
        result["build_s"] = model.build_s
        result["prompt_tokens"] = len(PROMPT_TINY)
        result["history"] = CONFIGS[args.model]["policy"]["window"]
        result["notes"] = NOTES

    result["peak_rss_mb"] = peak_rss_mb()
    if args.device == "cuda":
        result["cuda_peak_mb"] = torch.cuda.max_memory_allocated() / 2**20
    result["wall_s"] = time.perf_counter() - t_start
    result["load_average"] = [load_start, os.getloadavg()[0]]  # 1-minute, at start and end
    log(f"peak RSS {result['peak_rss_mb']:.0f} MB, wall {result['wall_s']:.1f} s, "
        f"1-min load average {load_start:.2f} at start, {result['load_average'][1]:.2f} at end")
    if args.json:
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
