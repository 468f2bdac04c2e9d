#!/usr/bin/env python3
"""Write the decoder and policy-head fixture ``tests/fixtures/decoder_tiny.safetensors``
(docs/fixtures.md, section "Decoder and policy fixture").

    python reference/make_decoder_fixtures.py [--seed 0] [--out tests/fixtures]
                                              [--tokenizer weights/tokenizer_tiny.json]

A tiny MPT + OpenFlamingo gated cross-attention decoder (docs/model.md §6) and the LSTM policy
head (docs/model.md §7) with randomised weights under the authors' names (``lang_encoder.*``,
``lm_head.*``), run over one episode of 20 control steps: a first subtask of 14 steps (so
steps 13 and 14 of it run past the 12-step window and re-run the LSTM over the last 12
features), ``reset()``, and a second subtask of 6 steps. Each step has its own instruction
(five different ones: short, with surrounding whitespace, non-ASCII needing NFC, and one
longer than 32 tokens, which is truncated), its own ``robot_obs`` and media tokens; the media
change every second step (see ``MEDIA_EVERY`` and docs/fixtures.md: every step would not fit
the 3 MB budget), and ``--media-every-step`` writes them for every step.

Checks before writing (all must pass):
* OpenFlamingo's own ``GatedCrossAttentionBlock`` (installed open-flamingo) and the port in
  ``robouniview_ref/decoder.py`` give the same decoder output;
* the upstream-shaped stateful LSTM history code equals the one-rule form of docs/model.md §7
  (last output of the LSTM run from zero over the most recent min(t, 12) features);
* an independent float64 evaluation of the formulas of docs/model.md that reads only the state dict and
  the token ids agrees with every stored stage (relative error < 1e-5);
* every gripper probability is at least 1e-3 away from 0.5 (otherwise the weights are drawn
  again from the next sub-seed);
* typical port mistakes (all layers instead of layers - 1, ALiBi slopes in the wrong head
  order, the prompt padded to 32 tokens, no LSTM re-run past the window) change a stored
  stage of some step by a relative error above 1e-2.

Byte-reproducible: the same seed, tokenizer file and library versions give the same bytes.
"""

import argparse
import hashlib
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_fixtures as mf  # noqa: E402  (its byte-reproducible safetensors writer)
from robouniview_ref import decoder as dec  # noqa: E402
from robouniview_ref import policy as pol  # noqa: E402

import tokenizers  # noqa: E402
from tokenizers import Tokenizer  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
SCRIPT_NAME = "reference/make_decoder_fixtures.py"
OUT_NAME = "decoder_tiny.safetensors"

# The writer in make_fixtures.py knows f32 and u8; token ids and the step count are u32.
mf._ST_DTYPES.setdefault(np.dtype(np.uint32), "U32")

MEDIA_DIM = 64          # = the vision width of the tiny configuration
MEDIA_TOKENS = 464      # 400 unified-view tokens + 64 perceiver latents
MAX_TOKENS = 32
DECODER = {
    "d_model": 64, "heads": 4, "layers": 3, "mlp_ratio": 4, "vocab": None,  # vocab: tokenizer size
    "alibi_bias_max": 8, "ln_eps": 1e-05,
    "cross_heads": 2, "cross_dim_head": 16, "cross_ff_mult": 4,
    "hidden_layers": dec.BEFORE_LAST,
}
POLICY = {"lstm_hidden": 32, "lstm_layers": 4, "window": 12, "mlp": [32, 16, 8]}

# The episode: (instruction, number of steps). A reset() comes before the first step of each
# subtask. Subtask 1 has 14 steps (> window 12), subtask 2 has 6.
LONG = ("carefully lift the pink block from the sliding cabinet, rotate it ninety degrees to the "
        "right and then place it on top of the blue block next to the drawer")
SUBTASKS = [
    [("push the pink block to the left", 4), ("  open the drawer\n", 3), (LONG, 4),
     ("Place the pink block in the sliding cabinet, please.", 3)],
    [("rotate the blue block right \u2014 gently, cafe\u0301 style", 3),
     ("push the pink block to the left", 3)],
]
MEDIA_EVERY = 2  # new media on every second step and on the first step of a subtask
GRIPPER_MARGIN = 1e-3


# --------------------------------------------------------------------------------------------
def episode(seed: int, media_every: int):
    """Per step: instruction, reset flag, robot_obs (f32 [15]) and media (f32 [464, 64], or
    None when the previous step's media are reused)."""
    rs = np.random.RandomState(seed + 2000)
    steps = []
    for sub in SUBTASKS:
        first = True
        # CALVIN robot_obs: tcp pos (3), tcp euler (3), gripper width, 7 joints, gripper action.
        pos = np.array([rs.uniform(-0.25, 0.25), rs.uniform(-0.25, 0.25), rs.uniform(0.45, 0.65)])
        orn = np.array([math.pi + rs.uniform(-0.2, 0.2), rs.uniform(-0.2, 0.2), rs.uniform(-1.5, 1.5)])
        joints = rs.uniform(-2.0, 2.0, 7)
        for text, n in sub:
            for _ in range(n):
                pos = pos + rs.normal(0, 0.01, 3)
                orn = orn + rs.normal(0, 0.03, 3)
                joints = joints + rs.normal(0, 0.02, 7)
                grip = 1.0 if rs.uniform() < 0.5 else -1.0
                width = rs.uniform(0.0, 0.08) if grip > 0 else rs.uniform(0.0, 0.02)
                obs = np.concatenate([pos, orn, [width], joints, [grip]]).astype(np.float32)
                steps.append({"instruction": text, "reset": first, "robot_obs": obs})
                first = False
    # Both gripper states occur in each subtask.
    for s in (steps[:14], steps[14:]):
        g = {float(x["robot_obs"][14]) for x in s}
        assert g == {-1.0, 1.0}, g
    rm = np.random.RandomState(seed + 3000)
    for i, st in enumerate(steps):
        new = st["reset"] or i % media_every == 0
        st["media"] = rm.normal(0, 1, (MEDIA_TOKENS, MEDIA_DIM)).astype(np.float32) if new else None
    return steps


@torch.no_grad()
def randomize_(lang: dec.FlamingoMPT, head: pol.PolicyHead, cfg: dict) -> None:
    """Every parameter re-drawn at a sensible scale, nothing trivially 0 or 1 (upstream leaves
    LayerNorms at 1/0 and the tanh gates at 0, which would hide the cross-attention)."""
    ln = set()
    for mod in list(lang.modules()) + list(head.modules()):
        if isinstance(mod, torch.nn.LayerNorm):
            assert mod.eps == cfg["ln_eps"]
            mod.weight.copy_(1.0 + 0.1 * torch.randn_like(mod.weight))
            ln.add(id(mod.weight))
            if mod.bias is not None:
                mod.bias.copy_(0.1 * torch.randn_like(mod.bias))
                ln.add(id(mod.bias))
    for name, p in lang.named_parameters():
        if id(p) in ln:
            if name.endswith(("q_ln.weight", "k_ln.weight")):
                p.mul_(1.5)  # attention logits of std ~1.5: neither uniform nor one-hot
            continue
        if name.endswith(("attn_gate", "ff_gate")):
            sign = 1.0 if torch.rand(()) < 0.5 else -1.0
            p.copy_(sign * (0.4 + 0.8 * torch.rand_like(p)))  # |tanh| in [0.38, 0.83]
        elif name == "transformer.wte.weight":
            p.copy_(torch.randn_like(p))
        elif name.endswith("weight") and p.dim() == 2:
            p.copy_(torch.randn_like(p) / p.shape[1] ** 0.5)
            if name.endswith("attn.to_q.weight"):
                p.mul_(1.5)
            elif name.endswith("attn.to_kv.weight"):
                p[: p.shape[0] // 2] *= 1.5  # the k half
        else:
            raise KeyError(f"no randomisation rule for {name}")
    for name, p in head.named_parameters():
        if name.startswith("rnn."):
            if name.startswith("rnn.weight_"):
                # gain 3 above the first layer (and on the recurrent weights): with plain
                # 1/sqrt(fan_in) each layer's h is ~3x smaller than its input and the 4-layer
                # output barely moves from step to step
                gain = 1.0 if name == "rnn.weight_ih_l0" else 3.0
                p.copy_(gain * torch.randn_like(p) / p.shape[1] ** 0.5)
            else:
                p.copy_(0.1 * torch.randn_like(p))
        elif name == "embed_gripper_state.0.weight":
            p.copy_(torch.randn_like(p))
        elif name.endswith("weight"):
            # He scale before ReLUs, and x2.5 on the heads' first layer (the LSTM output is
            # small), so actions and gripper logits are not squashed towards 0
            gain = 2.5 if name.endswith("mlp.0.weight") else 1.0
            p.copy_(gain * torch.randn_like(p) * (2.0 / p.shape[1]) ** 0.5)
        elif name.endswith("bias"):
            p.copy_(0.1 * torch.randn_like(p))
        else:
            raise KeyError(f"no randomisation rule for {name}")


def build(cfg: dict, policy_cfg: dict, media_token_id: int, seed: int, use_upstream=True):
    torch.manual_seed(seed)
    lang = dec.FlamingoMPT(cfg, MEDIA_DIM, media_token_id, use_upstream=use_upstream)
    head = pol.PolicyHead(policy_cfg, cfg["d_model"])
    randomize_(lang, head, cfg)
    return lang.eval(), head.eval()


@torch.no_grad()
def run_episode(lang, head, tok, steps, cfg):
    out = []
    media = None
    head.reset()
    sub_features = []
    for s, st in enumerate(steps):
        if st["reset"]:
            head.reset()
            sub_features = []
        if st["media"] is not None:
            media = torch.from_numpy(st["media"])
        ids, full_len = dec.tokenize(tok, st["instruction"], MAX_TOKENS)
        ids_t = torch.tensor([ids], dtype=torch.long)
        hs, final = lang(ids_t, media[None, None])
        hidden = lang.policy_hidden(ids_t, media[None, None], cfg["hidden_layers"])
        assert torch.equal(hidden, hs[-1]) and len(hs) == cfg["layers"]
        obs = torch.from_numpy(st["robot_obs"])[None]
        r = head.step(hidden, obs)
        sub_features.append(r["feature"][0])
        # docs/model.md §7: the same output by the one-rule form.
        alt = head.window_rule_output(torch.stack(sub_features))
        torch.testing.assert_close(alt, r["lstm_out"][0], rtol=1e-5, atol=1e-6)
        out.append({
            "ids": ids, "full_len": full_len, "hidden": hidden[0], "hidden_final_norm": final[0],
            "pooled": r["pooled"][0], "feature": r["feature"][0], "lstm_out": r["lstm_out"][0],
            "action": r["action"][0], "gripper_prob": r["gripper_prob"][0], "rerun": r["rerun"],
            "t": len(sub_features),
        })
    return out


# --------------------------------------------------------------------------------------------
def float64_spec(sd: dict, cfg: dict, pcfg: dict, steps, results) -> dict:
    """docs/model.md §6-§7 from the formulas, float64, from the state dict and the token ids only."""
    sd = {k: v.double() for k, v in sd.items()}
    D, H, L = cfg["d_model"], cfg["heads"], cfg["layers"]
    hd, eps = D // H, cfg["ln_eps"]
    ch, cd = cfg["cross_heads"], cfg["cross_dim_head"]
    slopes = torch.tensor([2.0 ** (-(h + 1) * cfg["alibi_bias_max"] / H) for h in range(H)],
                          dtype=torch.float64)

    def ln(x, w, b=None):
        mu = x.mean(-1, keepdim=True)
        var = ((x - mu) ** 2).mean(-1, keepdim=True)
        y = (x - mu) / torch.sqrt(var + eps) * w
        return y if b is None else y + b

    def gelu(x):
        return 0.5 * x * (1 + torch.erf(x / math.sqrt(2)))

    def layer(x, media, i, T):
        c = f"lang_encoder.gated_cross_attn_layers.{i}."
        q = ln(x, sd[c + "attn.norm.weight"], sd[c + "attn.norm.bias"]) @ sd[c + "attn.to_q.weight"].T
        k, v = (media @ sd[c + "attn.to_kv.weight"].T).split(ch * cd, -1)
        q, k, v = (z.reshape(-1, ch, cd).transpose(0, 1) for z in (q, k, v))
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(cd), -1)  # all 464 tokens, no mask
        o = (a @ v).transpose(0, 1).reshape(T, ch * cd) @ sd[c + "attn.to_out.weight"].T
        x = x + torch.tanh(sd[c + "attn_gate"]) * o
        f = ln(x, sd[c + "ff.0.weight"], sd[c + "ff.0.bias"]) @ sd[c + "ff.1.weight"].T
        x = x + torch.tanh(sd[c + "ff_gate"]) * (gelu(f) @ sd[c + "ff.3.weight"].T)
        b = f"lang_encoder.transformer.blocks.{i}."
        qkv = ln(x, sd[b + "ln_1.weight"]) @ sd[b + "attn.Wqkv.weight"].T
        q, k, v = qkv.split(D, -1)
        q, k = ln(q, sd[b + "attn.q_ln.weight"]), ln(k, sd[b + "attn.k_ln.weight"])
        q, k, v = (z.reshape(T, H, hd).transpose(0, 1) for z in (q, k, v))
        j = torch.arange(T, dtype=torch.float64)
        bias = slopes[:, None, None] * (j[None, None, :] - (T - 1))
        causal = j[None, :] > j[:, None]
        s = (q @ k.transpose(-1, -2)) / math.sqrt(hd) + bias
        s = s.masked_fill(causal, float("-inf"))
        o = (torch.softmax(s, -1) @ v).transpose(0, 1).reshape(T, D) @ sd[b + "attn.out_proj.weight"].T
        x = x + o
        m = ln(x, sd[b + "ln_2.weight"]) @ sd[b + "mlp.mlp_up.weight"].T
        return x + gelu(m) @ sd[b + "mlp.mlp_down.weight"].T

    def lstm(xs):
        """xs [t, D] from a zero state; last output of the top layer."""
        inp = xs
        for l in range(pcfg["lstm_layers"]):
            p = f"lm_head.rnn."
            Wi, Wh = sd[p + f"weight_ih_l{l}"], sd[p + f"weight_hh_l{l}"]
            bi, bh = sd[p + f"bias_ih_l{l}"], sd[p + f"bias_hh_l{l}"]
            h = torch.zeros(Wh.shape[1], dtype=torch.float64)
            c = torch.zeros_like(h)
            outs = []
            for x in inp:
                gi, gf, gg, go = (Wi @ x + bi + Wh @ h + bh).chunk(4)
                c = torch.sigmoid(gf) * c + torch.sigmoid(gi) * torch.tanh(gg)
                h = torch.sigmoid(go) * torch.tanh(c)
                outs.append(h)
            inp = torch.stack(outs)
        return inp[-1]

    def mlp(x, pre, final):
        for i in (0, 2, 4):
            x = torch.relu(x @ sd[f"{pre}.mlp.{i}.weight"].T + sd[f"{pre}.mlp.{i}.bias"])
        return final(x @ sd[f"{pre}.mlp.6.weight"].T + sd[f"{pre}.mlp.6.bias"])

    out = {k: [] for k in ("hidden", "hidden_final_norm", "pooled", "feature", "lstm_out", "action",
                           "gripper_prob")}
    media, feats = None, []
    for st, r in zip(steps, results):
        if st["reset"]:
            feats = []
        if st["media"] is not None:
            media = torch.from_numpy(st["media"]).double()
        ids = torch.tensor(r["ids"])
        T = len(ids)
        x = sd["lang_encoder.transformer.wte.weight"][ids]
        for i in range(L - 1):
            x = layer(x, media, i, T)
        out["hidden"].append(x)
        out["hidden_final_norm"].append(ln(layer(x, media, L - 1, T), sd["lang_encoder.transformer.ln_f.weight"]))
        pooled = x.max(0).values
        obs = torch.from_numpy(st["robot_obs"]).double()
        arm = torch.relu(obs[:6] @ sd["lm_head.embed_arm_state.0.weight"].T + sd["lm_head.embed_arm_state.0.bias"])
        gi = int((float(obs[14]) + 1.0) / 2)  # .long(): truncation toward zero
        grip = torch.relu(sd["lm_head.embed_gripper_state.0.weight"][gi])
        state = torch.cat([arm, grip]) @ sd["lm_head.embed_state.weight"].T + sd["lm_head.embed_state.bias"]
        feat = pooled + state
        feats.append(feat)
        h = lstm(torch.stack(feats[-pcfg["window"]:]))
        pose = mlp(h, "lm_head.actions", torch.tanh)
        prob = mlp(h, "lm_head.gripper", torch.sigmoid)
        out["pooled"].append(pooled)
        out["feature"].append(feat)
        out["lstm_out"].append(h)
        out["gripper_prob"].append(prob)
        out["action"].append(torch.cat([pose, torch.tensor([1.0 if prob > 0.5 else -1.0], dtype=torch.float64)]))
    return out


@torch.no_grad()
def sensitivity(lang, head, tok, steps, cfg, res) -> None:
    """Typical port mistakes must move the stored stages by much more than the tolerance."""
    pad_id = tok.token_to_id("<PAD>")
    errs = {"hidden": [], "alibi": [], "pad": [], "window": []}
    media = None
    carried = None
    for st, r in zip(steps, res):
        if st["media"] is not None:
            media = torch.from_numpy(st["media"])[None, None]
        ids = torch.tensor([r["ids"]])
        hs, final = lang(ids, media)
        # (1) every layer instead of the first layers - 1 (hidden_states[-1] misread)
        x = hs[-1]
        x = lang.gated_cross_attn_layers[-1](x, media, media_locations=ids == lang.media_token_id)
        x = lang.transformer["blocks"][-1](x, attn_bias=lang.attn_bias(torch.ones_like(ids, dtype=torch.bool), x.dtype, x.device))
        errs["hidden"].append(rel_err(x[0], r["hidden"]))
        # (2) ALiBi slopes in reverse head order
        orig = lang.attn_bias
        lang.attn_bias = lambda m, d, dev: orig(m, d, dev).flip(1)
        errs["alibi"].append(rel_err(lang(ids, media)[0][-1][0], r["hidden"]))
        lang.attn_bias = orig
        # (3) the training-time padding to 32 tokens (pads masked as keys, but max-pooled)
        T = ids.shape[1]
        if T < MAX_TOKENS:
            pids = torch.cat([ids, torch.full((1, MAX_TOKENS - T), pad_id)], 1)
            mask = torch.arange(MAX_TOKENS)[None] < T
            ph = lang(pids, media, attention_mask=mask)[0][-1]
            errs["pad"].append(rel_err(ph[0].max(0).values, r["pooled"]))
        # (4) carrying the LSTM state past the window instead of re-running the last 12
        if st["reset"]:
            carried = None
        y, carried = head.rnn(r["feature"][None, None], carried)
        if r["rerun"]:
            errs["window"].append(rel_err(y[0, -1], r["lstm_out"]))
    print("the fixture catches (max over steps of the relative error):")
    for name, what in (("hidden", "all layers instead of layers - 1 -> hidden"),
                       ("alibi", "ALiBi slopes reversed -> hidden"),
                       ("pad", "padding the prompt to 32 tokens -> pooled"),
                       ("window", "no LSTM re-run past 12 steps -> lstm_out")):
        lo, hi = min(errs[name]), max(errs[name])
        print(f"  {what:45s} {hi:.1e} (min over steps {lo:.1e})")
        assert hi > 1e-2, (name, hi)


def rel_err(a, b) -> float:
    a, b = a.double(), b.double()
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def versions(open_flamingo_version) -> str:
    return (f"{SCRIPT_NAME}; torch {torch.__version__}; open-flamingo {open_flamingo_version}; "
            f"tokenizers {tokenizers.__version__}; numpy {np.__version__}")


def make(seed: int, tok_path: Path, out_path: Path, media_every: int) -> dict:
    tok_text = tok_path.read_text(encoding="utf-8")
    tok = Tokenizer.from_str(tok_text)
    vocab = tok.get_vocab_size(with_added_tokens=True)
    media_id = tok.token_to_id("<image>")
    for t, want in (("<|endofchunk|>", vocab - 3), ("<image>", vocab - 2), ("<PAD>", vocab - 1)):
        assert tok.token_to_id(t) == want, f"{t} is not id {want}"
    cfg = dict(DECODER, vocab=vocab)
    steps = episode(seed, media_every)

    for attempt in range(100):
        sub_seed = seed * 1000 + attempt
        lang, head = build(cfg, POLICY, media_id, sub_seed)
        if lang.open_flamingo_version is None:
            print("warning: open-flamingo not installed, using the port of GatedCrossAttentionBlock")
        res = run_episode(lang, head, tok, steps, cfg)
        probs = [float(r["gripper_prob"]) for r in res]
        if min(abs(p - 0.5) for p in probs) >= GRIPPER_MARGIN:
            break
        print(f"sub-seed {sub_seed}: a gripper probability is within {GRIPPER_MARGIN} of 0.5, redrawing")
    else:
        raise RuntimeError("no sub-seed gave gripper probabilities away from 0.5")

    # Cross-check 1: OpenFlamingo's class vs the port.
    if lang.open_flamingo_version is not None:
        lang2, head2 = build(cfg, POLICY, media_id, sub_seed, use_upstream=False)
        lang2.load_state_dict(lang.state_dict())
        res2 = run_episode(lang2, head2, tok, steps, cfg)
        e = max(rel_err(a["hidden"], b["hidden"]) for a, b in zip(res2, res))
        print(f"open-flamingo {lang.open_flamingo_version} GatedCrossAttentionBlock vs port: rel err {e:.1e}")
        assert e < 1e-6, e

    # Cross-check 2: float64 formulas of docs/model.md.
    sd = {"lang_encoder." + k: v for k, v in lang.state_dict().items()}
    sd.update({"lm_head." + k: v for k, v in head.state_dict().items()})
    f64 = float64_spec(sd, cfg, POLICY, steps, res)
    print("fp32 reference vs float64 docs/model.md formulas (max over steps of max|a-b|/max|b|):")
    for k in f64:
        e = max(rel_err(r[k], b) for r, b in zip(res, f64[k]))
        print(f"  {k:18s} {e:.1e}")
        assert e < 1e-5, f"{k}: {e}"
    for r, b in zip(res, f64["action"]):
        assert float(r["action"][6]) == float(b[6])
    sensitivity(lang, head, tok, steps, cfg, res)

    # Tensors.
    tensors = dict(sd)
    tensors = {k: v.detach().contiguous().numpy() for k, v in tensors.items()}
    tensors["input.steps"] = np.array([len(steps)], np.uint32)
    for s, (st, r) in enumerate(zip(steps, res)):
        p = f"input.step.{s}."
        if st["media"] is not None:
            tensors[p + "media"] = st["media"]
        tensors[p + "robot_obs"] = st["robot_obs"]
        tensors[p + "instruction"] = np.frombuffer(st["instruction"].encode("utf-8"), np.uint8).copy()
        tensors[p + "reset"] = np.array([1 if st["reset"] else 0], np.uint8)
        e = f"expected.step.{s}."
        tensors[e + "token_ids"] = np.array(r["ids"], np.uint32)
        for k in ("hidden", "hidden_final_norm", "pooled", "feature", "lstm_out", "action", "gripper_prob"):
            tensors[e + k] = r[k].detach().contiguous().numpy().astype(np.float32)
    config = {"vision": {"width": MEDIA_DIM}, "decoder": cfg, "policy": POLICY}
    meta = {
        "robouniview.format": "fixture",
        "robouniview.version": "1",
        "robouniview.config": json.dumps(config),
        "robouniview.tokenizer": tok_text,
        "robouniview.seed": str(sub_seed),
        "robouniview.generator": versions(lang.open_flamingo_version),
    }
    mf.save_safetensors(tensors, out_path, meta)

    # Summary of the episode.
    print(f"\nepisode ({len(steps)} steps, media every {media_every}):")
    for s, (st, r) in enumerate(zip(steps, res)):
        print(f"  step {s:2d} t={r['t']:2d}{' reset' if st['reset'] else '      '}"
              f"{' rerun' if r['rerun'] else '      '} media {'new ' if st['media'] is not None else 'same'}"
              f" T={len(r['ids']):2d}{'/' + str(r['full_len']) if r['full_len'] > MAX_TOKENS else '   '}"
              f" grip obs {st['robot_obs'][14]:+.0f} p={float(r['gripper_prob']):.4f} "
              f"action {np.array2string(r['action'].numpy(), precision=3, suppress_small=True)}"
              f"  {st['instruction'].strip()[:40]!r}")
    assert any(r["full_len"] > MAX_TOKENS for r in res), "no instruction is truncated"
    assert any(r["rerun"] for r in res) and any(not r["rerun"] and r["t"] > 1 for r in res)
    assert {float(r["action"][6]) for r in res} == {-1.0, 1.0}
    return tensors


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="tests/fixtures",
                    help="output folder; a relative path is taken from the repository root")
    ap.add_argument("--tokenizer", default="weights/tokenizer_tiny.json",
                    help="tokenizer.json (written by reference/train_tokenizer.py)")
    ap.add_argument("--media-every-step", action="store_true",
                    help="new media on every step (about 4 MB instead of under 3 MB)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = REPO_ROOT / out
    tok_path = Path(args.tokenizer)
    if not tok_path.is_absolute():
        tok_path = REPO_ROOT / tok_path

    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)

    path = out / OUT_NAME
    tensors = make(args.seed, tok_path, path, 1 if args.media_every_step else MEDIA_EVERY)
    mf.summary(path, tensors)
    size = path.stat().st_size
    print(f"\n{path} {size / 1e6:.2f} MB md5 {hashlib.md5(path.read_bytes()).hexdigest()}")
    if not args.media_every_step:
        assert size < 3e6, size
    return 0


if __name__ == "__main__":
    sys.exit(main())
