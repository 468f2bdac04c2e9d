#!/usr/bin/env python3
"""Convert the authors' RoboUniView checkpoints into the engine's weight file.

    python reference/convert_checkpoint.py \\
        --finetune robouniview_finetune.pth --pretrain robouniview_pretrain.pth \\
        --clip ViT-L-14.pt --mpt mpt-1b-redpajama-200b-dolly/ \\
        [--config config.json] [--hidden-layers before_last|final_norm] [--dtype f32|f16] \\
        --out robouniview.safetensors

Inputs (each optional, at least one; precedence: fine-tune > pre-train > CLIP / MPT):

* ``--finetune``: the authors' fine-tune checkpoint, ``{"model_state_dict": ...}`` as
  ``train.py`` saves it: ``get_checkpoint(ddp_model)``, so every name has the DDP prefix
  ``module.`` and the frozen parameters are deleted under the name ``named_parameters()``
  reports first (the CLIP encoder, the UVFormer with ``train_uvformer: false``, ``ln_f``, and the
  MPT blocks as ``lang_encoder.transformer.blocks.N.decoder_layer.*``; they stay reachable as
  ``lang_encoder.old_decoder_blocks.N.*``). The gated cross-attention layers are trained and
  appear twice (``lang_encoder.transformer.blocks.N.gated_cross_attn_layer.*`` and
  ``lang_encoder.gated_cross_attn_layers.N.*``).
* ``--pretrain``: the pre-training checkpoint (same layout), for the UVFormer. Older files name
  ``uvformer`` ``bevformer`` and ``alignment_layer`` ``bev2vision``; they are renamed as the
  authors' ``train.py`` does when it loads ``load_from_checkpoint``.
* ``--clip``: OpenAI CLIP ViT-L/14 as an open_clip / OpenAI state dict (``visual.*`` and the text
  tower): ``.pt`` / ``.bin`` (pickled state dict, or OpenAI's TorchScript archive) or
  ``.safetensors``.
* ``--mpt``: the MPT-1B Hugging Face folder (``pytorch_model.bin``, ``pytorch_model-*.bin`` or
  ``*.safetensors`` with ``transformer.*`` names; ``tokenizer.json``; ``config.json`` if present
  is cross-checked). ``--tokenizer`` overrides its ``tokenizer.json``.

The names are mapped to the engine's (``docs/weights.md``), the tensors the engine needs for the
configuration are listed (the same lists as the Rust ``tensor_specs`` functions), and three lists
are printed: missing, mis-shaped and extra; known-unused tensors are reported separately and
not written. Exit status 0: written; 1: missing, mis-shaped or non-finite tensors (nothing
written); 2: bad arguments or unreadable inputs.

The output is one ``.safetensors`` file (tensors sorted by name, f32 or f16) with the engine's
metadata (``robouniview.format`` = ``weights``, ``robouniview.version`` = ``1``,
``robouniview.config``, ``robouniview.tokenizer``, ``robouniview.converted_from``), and a copy of
the tokenizer as ``tokenizer.json`` beside it. The same inputs give the same bytes.
"""

import argparse
import copy
import json
import math
import os
import re
import struct
import sys
import zipfile
from pathlib import Path

import torch

SCRIPT_NAME = "reference/convert_checkpoint.py"

# --------------------------------------------------------------------------------------------
# Configuration: the paper model, docs/weights.md "Configuration schema" and "Decoder and policy
# head configuration" (the JSON there, field for field). Every field of every section is written
# to the output, so the file does not depend on the engine's defaults.
# --------------------------------------------------------------------------------------------
PAPER_CONFIG = {
    "vision": {"image_size": 224, "patch_size": 14, "width": 1024, "layers": 24, "heads": 16,
               "mlp_dim": 4096, "act": "quick_gelu", "ln_eps": 1e-05,
               "mean": [0.48145466, 0.4578275, 0.40821073], "std": [0.26862954, 0.26130258, 0.27577711]},
    "uvformer": {"layers": 2, "heads": 8, "points": 4, "z_anchors": 5, "grid": [20, 20],
                 "pc_range": [-0.5, -0.5, 0.3, 0.5, 0.5, 0.8], "voxel": [0.05, 0.05, 0.1]},
    "petr": {"depths": [0.05, 0.1, 0.15, 0.2], "range": [-0.2, -0.2, -0.05, 0.2, 0.2, 0.3], "hidden": 4096,
             "image_size": 84, "fov_deg": 75.0},
    "perceiver": {"layers": 6, "heads": 8, "dim_head": 64, "latents": 64, "ff_mult": 4},
    "cameras": {"static": {"width": 200, "height": 200}, "gripper": {"width": 84, "height": 84}},
    "decoder": {"d_model": 2048, "heads": 16, "layers": 24, "mlp_ratio": 4, "vocab": 50280,
                "alibi_bias_max": 8, "ln_eps": 1e-05, "cross_heads": 8, "cross_dim_head": 64,
                "cross_ff_mult": 4, "hidden_layers": "before_last"},
    "policy": {"lstm_hidden": 1024, "lstm_layers": 4, "window": 12, "mlp": [1024, 512, 256]},
}
HIDDEN_LAYERS = ("before_last", "final_norm")
CAMERAS = 2            # static, gripper (the authors' cam_trained)
ARM_DIMS = 6
FLAMINGO_TOKENS = ("<|endofchunk|>", "<image>")   # factory.py: additional_special_tokens
PAD_TOKEN = "<PAD>"                                # factory.py: pad_token if the tokenizer has none
PRECEDENCE = ("finetune", "pretrain", "clip", "mpt")


class InputError(Exception):
    """Bad arguments or unreadable inputs (exit status 2)."""


# --------------------------------------------------------------------------------------------
# The tensors the engine reads (crates/robouniview/src/internals/model/{vit,uvformer,petr,perceiver,decoder,policy_head}.rs)
# --------------------------------------------------------------------------------------------
def used_layers(dec: dict) -> int:
    return dec["layers"] - 1 if dec["hidden_layers"] == "before_last" else dec["layers"]


def engine_specs(cfg: dict) -> dict:
    """name -> shape of every tensor the engine needs for ``cfg`` (all sections present)."""
    s = {}
    v = cfg["vision"]
    d, p = v["width"], v["patch_size"]
    g = v["image_size"] // p
    pre = "vision_encoder.visual."
    s[pre + "conv1.weight"] = [d, 3, p, p]
    s[pre + "class_embedding"] = [d]
    s[pre + "positional_embedding"] = [g * g + 1, d]
    s[pre + "ln_pre.weight"] = [d]
    s[pre + "ln_pre.bias"] = [d]
    for i in range(v["layers"]):
        b = f"{pre}transformer.resblocks.{i}."
        s.update({b + "ln_1.weight": [d], b + "ln_1.bias": [d],
                  b + "attn.in_proj_weight": [3 * d, d], b + "attn.in_proj_bias": [3 * d],
                  b + "attn.out_proj.weight": [d, d], b + "attn.out_proj.bias": [d],
                  b + "ln_2.weight": [d], b + "ln_2.bias": [d],
                  b + "mlp.c_fc.weight": [v["mlp_dim"], d], b + "mlp.c_fc.bias": [v["mlp_dim"]],
                  b + "mlp.c_proj.weight": [d, v["mlp_dim"]], b + "mlp.c_proj.bias": [d]})

    def lin(name, n, k):
        s[name + ".weight"] = [n, k]
        s[name + ".bias"] = [n]

    u = cfg["uvformer"]
    q = u["grid"][0] * u["grid"][1]
    hlp = u["heads"] * u["z_anchors"] * CAMERAS * u["points"]
    s["uvformer.query_embed.weight"] = [q, 2 * d]
    for i in range(u["layers"]):
        b = f"uvformer.decoder.layers.{i}."
        for n in ("q_proj", "k_proj", "v_proj", "out_proj"):
            lin(b + "self_attn." + n, d, d)
        s[b + "norm2.weight"] = [d]
        s[b + "norm2.bias"] = [d]
        lin(b + "cross_attn.sampling_offsets", hlp * 2, d)
        lin(b + "cross_attn.attention_weights", hlp, d)
        lin(b + "cross_attn.value_proj", d, d)
        lin(b + "cross_attn.output_proj", d, d)
    lin("alignment_layer", d, d)

    pc = cfg["petr"]
    for name, n, k in (("position_encoder.0", pc["hidden"], 3 * len(pc["depths"])),
                       ("position_encoder.2", d, pc["hidden"]),
                       ("adapt_pos3d.0", d, d), ("adapt_pos3d.2", d, d)):
        s[f"petr.{name}.weight"] = [n, k, 1, 1]
        s[f"petr.{name}.bias"] = [n]

    r = cfg["perceiver"]
    inner, ff = r["heads"] * r["dim_head"], d * r["ff_mult"]
    s["perceiver.latents"] = [r["latents"], d]
    for i in range(r["layers"]):
        a, f = f"perceiver.layers.{i}.0.", f"perceiver.layers.{i}.1."
        for n in ("norm_media", "norm_latents"):
            s[a + n + ".weight"] = [d]
            s[a + n + ".bias"] = [d]
        s[a + "to_q.weight"] = [inner, d]
        s[a + "to_kv.weight"] = [2 * inner, d]
        s[a + "to_out.weight"] = [d, inner]
        s[f + "0.weight"] = [d]
        s[f + "0.bias"] = [d]
        s[f + "1.weight"] = [ff, d]
        s[f + "3.weight"] = [d, ff]
    s["perceiver.norm.weight"] = [d]
    s["perceiver.norm.bias"] = [d]

    dc = cfg["decoder"]
    D = dc["d_model"]
    xin, xff = dc["cross_heads"] * dc["cross_dim_head"], D * dc["cross_ff_mult"]
    s["lang_encoder.transformer.wte.weight"] = [dc["vocab"], D]
    for i in range(used_layers(dc)):
        x = f"lang_encoder.gated_cross_attn_layers.{i}."
        s.update({x + "attn.norm.weight": [D], x + "attn.norm.bias": [D],
                  x + "attn.to_q.weight": [xin, D], x + "attn.to_kv.weight": [2 * xin, d],
                  x + "attn.to_out.weight": [D, xin], x + "attn_gate": [1],
                  x + "ff.0.weight": [D], x + "ff.0.bias": [D],
                  x + "ff.1.weight": [xff, D], x + "ff.3.weight": [D, xff], x + "ff_gate": [1]})
        b = f"lang_encoder.transformer.blocks.{i}."
        s.update({b + "ln_1.weight": [D], b + "attn.Wqkv.weight": [3 * D, D],
                  b + "attn.q_ln.weight": [D], b + "attn.k_ln.weight": [D],
                  b + "attn.out_proj.weight": [D, D], b + "ln_2.weight": [D],
                  b + "mlp.mlp_up.weight": [dc["mlp_ratio"] * D, D],
                  b + "mlp.mlp_down.weight": [D, dc["mlp_ratio"] * D]})
    if dc["hidden_layers"] == "final_norm":
        s["lang_encoder.transformer.ln_f.weight"] = [D]

    pol = cfg["policy"]
    h = pol["lstm_hidden"]
    for layer in range(pol["lstm_layers"]):
        n = lambda k: f"lm_head.rnn.{k}_l{layer}"  # noqa: E731
        s[n("weight_ih")] = [4 * h, D if layer == 0 else h]
        s[n("weight_hh")] = [4 * h, h]
        s[n("bias_ih")] = [4 * h]
        s[n("bias_hh")] = [4 * h]
    for head, out in (("actions", ARM_DIMS), ("gripper", 1)):
        widths = [h] + list(pol["mlp"]) + [out]
        for i in range(len(widths) - 1):
            lin(f"lm_head.{head}.mlp.{2 * i}", widths[i + 1], widths[i])
    lin("lm_head.embed_arm_state.0", D, ARM_DIMS)
    s["lm_head.embed_gripper_state.0.weight"] = [2, D]
    lin("lm_head.embed_state", D, 2 * D)
    return s


# The occupancy decoder of the pre-training (the authors' occ_head.py; docs/occupancy.md). Optional:
# written when one source holds all of it, under the authors' names, sized from its tensors as the
# engine's ``OccupancyConfig::from_file`` sizes it. BatchNorm's num_batches_tracked is not read.
OCC_PREFIXES = ("Upsample2d_3d.", "occ_decoder.")
OCC_PROBE = "Upsample2d_3d.Up2d_3d.0.weight"


def occupancy_specs(cin: int, c: int, z: int, out: int) -> dict:
    """name -> shape of every decoder tensor (the Rust ``occupancy::tensor_specs``)."""
    u, d = "Upsample2d_3d.", "occ_decoder."
    layers = [(u + "Up2d_3d.0", u + "Up2d_3d.1", [c * z, cin, 1, 1])]
    for mod, convs in ((u + "Conv3d_1", [(0, c, c), (3, c, c)]),
                       (u + "Conv3d_2", [(0, c, 2 * c), (3, 2 * c, 2 * c), (6, 2 * c, c)]),
                       (u + "Conv3d_3", [(0, c, c), (3, c, c)]),
                       (d + "Conv3d_1", [(0, c, c), (3, c, c)]),
                       (d + "Conv3d_2", [(0, c, c // 2), (3, c // 2, c // 2)]),
                       (d + "Conv3d_3", [(0, c // 2, c // 4)])):
        for i, ci, co in convs:
            layers.append((f"{mod}.{i}", f"{mod}.{i + 1}", [co, ci, 3, 3, 3]))
    layers.append((d + "Conv3d_3.3", None, [out, c // 4, 1, 1, 1]))
    s = {}
    for conv, bn, shape in layers:
        s[conv + ".weight"] = shape
        if bn:
            for part in ("weight", "bias", "running_mean", "running_var"):
                s[f"{bn}.{part}"] = [shape[0]]
    return s


def occupancy_tensors(sources: list, cfg: dict) -> tuple:
    """(name -> tensor to write, report lines). All from the highest-precedence source that holds
    the decoder's first weight: its BatchNorm statistics belong to its parameters (a fine-tune
    keeps only the buffers of this frozen module)."""
    src = next((s for s in sources if OCC_PROBE in s.tensors), None)
    if src is None:
        return {}, ["occupancy decoder: not in the inputs (optional; the pre-training checkpoint holds it)"]
    t = src.tensors
    try:
        cz, cin = t[OCC_PROBE].shape[:2]
        c = t["Upsample2d_3d.Conv3d_1.0.weight"].shape[0]
        out = t["occ_decoder.Conv3d_3.3.weight"].shape[0]
    except (KeyError, ValueError) as e:
        return {}, [f"WARNING: occupancy decoder in the {src.role} is incomplete ({e}): not written"]
    problems = []
    if c < 4 or c % 4 or cz % c or (cz // c) % 2 or cin != cfg["vision"]["width"]:
        problems.append(f"sizes in {cin}, channels {c}, {cz} = channels x z (z even, channels a multiple of 4, "
                        f"in = vision width {cfg['vision']['width']})")
    specs = occupancy_specs(cin, c, cz // max(c, 1), out) if not problems else {}
    for n, shape in specs.items():
        if n not in t:
            problems.append(f"{n}: missing")
        elif list(t[n].shape) != shape or not t[n].is_floating_point():
            problems.append(f"{n}: {list(t[n].shape)} {t[n].dtype}, expected {shape}")
        elif not bool(torch.isfinite(t[n]).all()):
            problems.append(f"{n}: non-finite")
    if problems:
        return {}, [f"WARNING: occupancy decoder in the {src.role} not written ({len(problems)} problems):"] + \
            [f"  {p}" for p in compress(problems)[:8]]
    lines = [f"occupancy decoder: {len(specs)} tensors from the {src.role} (in {cin}, channels {c}, z {cz // c}, "
             f"out {out}), written"]
    for s in sources:
        if s is src:
            continue
        differ = [n for n in specs if n in s.tensors and not same(s.tensors[n], t[n])]
        if differ:
            lines.append(f"  the {s.role}'s copies of {len(differ)} decoder tensors differ (the {src.role}'s are written "
                         "with the parameters they belong to): " + ", ".join(compress(differ)[:4]))
    return {n: t[n] for n in specs}, lines


def unused_reason(name: str, cfg: dict):
    """Why a tensor the engine does not read is expected in the authors' files, or None."""
    if name.startswith("vision_encoder.visual."):
        rest = name[len("vision_encoder.visual."):]
        if rest.startswith("ln_post.") or rest == "proj":
            return "vision: ln_post, proj (the engine takes the tokens before ln_post)"
        return None
    if name.startswith("vision_encoder."):
        return "CLIP text tower and other non-visual CLIP entries (only vision_encoder.visual runs)"
    if re.fullmatch(r"uvformer\.decoder\.layers\.\d+\.(norm1|norm3|linear1|linear2)\.(weight|bias)", name):
        return "uvformer: norm1, norm3, linear1, linear2 (use_ffn: false)"
    if re.fullmatch(r"uvformer\.(cam_level_embed|feat_level_embed|level_embed)", name):
        return "uvformer: level embeddings (computed, never passed to the decoder)"
    if name.startswith(("occ_decoder.", "Upsample2d_3d.")):
        return "occupancy head of the pre-training (docs/model.md §8, not run by the policy)"
    dc = cfg["decoder"]
    m = re.match(r"lang_encoder\.(transformer\.blocks|gated_cross_attn_layers)\.(\d+)\.", name)
    if m and used_layers(dc) <= int(m.group(2)) < dc["layers"]:
        return f"decoder: layer {m.group(2)} (before_last: the policy reads its input, hidden_states[-1])"
    if name in ("lang_encoder.transformer.ln_f.weight", "lang_encoder.transformer.norm_f.weight") \
            and dc["hidden_layers"] == "before_last":
        return "decoder: ln_f (before_last: never applied to hidden_states[-1])"
    return None


# --------------------------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------------------------
_ALIASES = [
    # (pattern, replacement, rank). Rank: the order in which the authors' module registers the
    # name (transformer.blocks first, then old_decoder_blocks, then gated_cross_attn_layers).
    # When one file holds a tensor under several names, load_state_dict leaves the value of the
    # name registered last in the model, and so does this converter.
    (re.compile(r"^lang_encoder\.transformer\.blocks\.(\d+)\.decoder_layer\."), r"lang_encoder.transformer.blocks.\1.", 0),
    (re.compile(r"^lang_encoder\.transformer\.blocks\.(\d+)\.gated_cross_attn_layer\."), r"lang_encoder.gated_cross_attn_layers.\1.", 0),
    (re.compile(r"^lang_encoder\.old_decoder_blocks\.(\d+)\."), r"lang_encoder.transformer.blocks.\1.", 1),
]


def strip_module(name: str) -> str:
    while name.startswith("module."):
        name = name[len("module."):]
    return name


def canonical(name: str) -> tuple:
    """An authors' name (``module.`` already stripped) -> (engine name, alias rank)."""
    for pat, rep, rank in _ALIASES:
        if pat.match(name):
            return pat.sub(rep, name, count=1), rank
    return name, 2


def unit(name: str) -> str:
    """The module whose parameters are frozen or trained together (factory.py sets requires_grad
    per module): a checkpoint holds all of a unit's tensors or none."""
    m = re.match(r"(lang_encoder\.(?:gated_cross_attn_layers|transformer\.blocks)\.\d+\.)", name)
    if m:
        return m.group(1)
    if name.startswith("lang_encoder.transformer."):          # wte, ln_f
        return ".".join(name.split(".")[:3]) + "."
    if name.startswith("vision_encoder."):
        return "vision_encoder."
    return name.split(".")[0] + "."


def compress(names) -> list:
    """Group names that differ only in their first numeric component: 'a.*.b [0-23]'."""
    groups = {}
    for n in sorted(names):
        m = re.search(r"(?<=\.)(\d+)(?=\.|$)", n)
        key = n if m is None else n[:m.start()] + "*" + n[m.end():]
        groups.setdefault(key, []).append(None if m is None else int(m.group(1)))
    out = []
    for key, idx in sorted(groups.items()):
        if idx == [None]:
            out.append(key)
        elif len(idx) == 1:
            out.append(key.replace("*", str(idx[0]), 1))
        else:
            out.append(f"{key} [{ranges(sorted(idx))}]")
    return out


def component_counts(names) -> dict:
    """Count names per module: the first name component (two for lang_encoder.*)."""
    out = {}
    for n in sorted(names):
        parts = n.split(".")
        key = ".".join(parts[:3] if parts[0] == "lang_encoder" and parts[1] == "transformer"
                       else parts[:2] if parts[0] in ("lang_encoder", "vision_encoder") else parts[:1])
        out[key] = out.get(key, 0) + 1
    return out


def ranges(v: list) -> str:
    parts, i = [], 0
    while i < len(v):
        j = i
        while j + 1 < len(v) and v[j + 1] == v[j] + 1:
            j += 1
        parts.append(str(v[i]) if i == j else f"{v[i]}-{v[j]}")
        i = j + 1
    return ",".join(parts)


# --------------------------------------------------------------------------------------------
# Reading the inputs
# --------------------------------------------------------------------------------------------
def _torch_load(path: Path, unsafe_pickle: bool):
    if zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            if any(n.endswith("constants.pkl") for n in z.namelist()):
                # OpenAI's CLIP release is a TorchScript archive (open_clip 2.x loads it so).
                return torch.jit.load(str(path), map_location="cpu").state_dict(), "TorchScript archive"
        mmap = True
    else:
        mmap = False
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True, mmap=mmap), "torch.load"
    except Exception as e:  # noqa: BLE001
        if not unsafe_pickle:
            raise InputError(f"{path}: torch.load(weights_only=True) failed ({str(e).splitlines()[0]}); "
                             "if you trust the file, pass --unsafe-pickle") from e
        return torch.load(str(path), map_location="cpu", weights_only=False), "torch.load (unsafe pickle)"


def load_state_dict(path: Path, unsafe_pickle: bool) -> tuple:
    """(flat dict name -> tensor or other value, description of the container)."""
    if not path.is_file():
        raise InputError(f"{path}: no such file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file
        return load_file(str(path)), "safetensors"
    obj, how = _torch_load(path, unsafe_pickle)
    desc = how
    for key in ("model_state_dict", "state_dict", "model"):
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj, desc = obj[key], f"{how}, ['{key}']"
            break
    if isinstance(obj, torch.nn.Module):
        obj, desc = obj.state_dict(), f"{how}, module.state_dict()"
    if not isinstance(obj, dict):
        raise InputError(f"{path}: not a state dict ({type(obj).__name__})")
    return dict(obj), desc


class Source:
    """One input, renamed to the engine's names."""

    def __init__(self, role: str, label: str):
        self.role, self.label = role, label
        self.tensors = {}      # engine name -> tensor
        self.origin = {}       # engine name -> the name in the file
        self.notes = []
        self.warnings = []
        self.skipped = []      # (name, why)

    def add_all(self, raw: dict, rename) -> None:
        cands = {}
        for name, value in raw.items():
            if not isinstance(value, torch.Tensor):
                self.skipped.append((name, type(value).__name__))
                continue
            new, rank = rename(name)
            cands.setdefault(new, []).append((rank, name, value))
        dual, differ = 0, 0
        for new, lst in cands.items():
            lst.sort(key=lambda t: (-t[0], t[1]))
            _, name, value = lst[0]
            for _, other, ov in lst[1:]:
                dual += 1
                if not same(value, ov):
                    differ += 1
                    self.warnings.append(f"{other} differs from {name} (one tensor in the authors' model); "
                                         f"using {name}, as load_state_dict would")
            self.tensors[new] = value
            self.origin[new] = name
        if dual:
            self.notes.append(f"{dual} tensors also stored under a second name: "
                              + (f"{differ} differ (see the warnings)" if differ else "all equal"))


def same(a: torch.Tensor, b: torch.Tensor) -> bool:
    if a.shape != b.shape:
        return False
    if a.dtype != b.dtype:
        if a.is_floating_point() and b.is_floating_point():
            return torch.equal(a.double(), b.double())
        return False
    return torch.equal(a, b)


def checkpoint_source(role: str, path: Path, unsafe_pickle: bool) -> Source:
    raw, desc = load_state_dict(path, unsafe_pickle)
    src = Source(role, path.name)
    counts = {"module": 0, "bevformer": 0, "bev2vision": 0}

    def rename(name):
        n = strip_module(name)
        counts["module"] += n != name
        # train.py (load_from_checkpoint): key.replace('bevformer','uvformer'), ('bev2vision','alignment_layer')
        if "bevformer" in n:
            counts["bevformer"] += 1
            n = n.replace("bevformer", "uvformer")
        if "bev2vision" in n:
            counts["bev2vision"] += 1
            n = n.replace("bev2vision", "alignment_layer")
        return canonical(n)

    src.add_all(raw, rename)
    src.notes.insert(0, f"{desc}: {len(raw)} entries, 'module.' stripped from {counts['module']}")
    if counts["bevformer"] or counts["bev2vision"]:
        src.notes.append(f"older names renamed: bevformer -> uvformer {counts['bevformer']}, "
                         f"bev2vision -> alignment_layer {counts['bev2vision']}")
    return src


def clip_source(path: Path, unsafe_pickle: bool) -> Source:
    raw, desc = load_state_dict(path, unsafe_pickle)
    src = Source("clip", path.name)
    nvis = 0

    def rename(name):
        nonlocal nvis
        n = strip_module(name)
        if not n.startswith("vision_encoder."):
            n = "vision_encoder." + n      # open_clip CLIP: visual.* and the text tower
        nvis += n.startswith("vision_encoder.visual.")
        return canonical(n)

    src.add_all(raw, rename)
    src.notes.insert(0, f"{desc}: {len(raw)} entries, {nvis} under visual.*")
    if nvis == 0:
        src.warnings.append("no visual.* tensors: an open_clip / OpenAI CLIP state dict is expected "
                            "(Hugging Face transformers CLIPModel names are not supported)")
    return src


def mpt_files(path: Path) -> tuple:
    """(weight files, folder) of an MPT Hugging Face folder (or one weight file in it)."""
    if path.is_file():
        return [path], path.parent
    if not path.is_dir():
        raise InputError(f"{path}: no such folder")
    for pattern in ("*.safetensors", "pytorch_model*.bin"):
        files = sorted(path.glob(pattern))
        if files:
            return files, path
    raise InputError(f"{path}: no *.safetensors or pytorch_model*.bin")


def mpt_source(path: Path, unsafe_pickle: bool) -> Source:
    files, folder = mpt_files(path)
    src = Source("mpt", ", ".join(f"{folder.name}/{f.name}" for f in files))
    raw, descs = {}, []
    for f in files:
        r, desc = load_state_dict(f, unsafe_pickle)
        raw.update(r)
        descs.append(desc)

    def rename(name):
        n = strip_module(name)
        if not n.startswith("lang_encoder."):
            n = "lang_encoder." + n        # MosaicGPT: transformer.{wte, blocks.N, ln_f}
        return canonical(n)

    src.add_all(raw, rename)
    src.notes.insert(0, f"{'; '.join(sorted(set(descs)))}: {len(raw)} entries")
    return src


# --------------------------------------------------------------------------------------------
# Tokenizer
# --------------------------------------------------------------------------------------------
def load_tokenizer(path: Path, special_tokens_map) -> tuple:
    """(tokenizer.json text, vocabulary size, notes). Adds OpenFlamingo's tokens if missing."""
    if not path.is_file():
        raise InputError(f"{path}: no such file (pass --tokenizer)")
    text = path.read_text(encoding="utf-8")
    try:
        from tokenizers import AddedToken, Tokenizer
    except ImportError as e:
        raise InputError("the `tokenizers` package is needed to read the tokenizer") from e
    tok = Tokenizer.from_str(text)
    notes = []
    has_pad = PAD_TOKEN in tok.get_vocab(with_added_tokens=True) or bool(special_tokens_map.get("pad_token"))
    missing = [t for t in FLAMINGO_TOKENS if tok.token_to_id(t) is None]
    if not has_pad:
        missing.append(PAD_TOKEN)
    if missing:
        # factory.py: add_special_tokens({"additional_special_tokens": ["<|endofchunk|>", "<image>"]}),
        # then {"pad_token": "<PAD>"} if the tokenizer has none; appended after the last id.
        tok.add_special_tokens([AddedToken(t, special=True, normalized=False) for t in missing])
        text = tok.to_str(pretty=True) + "\n"
        notes.append("added " + ", ".join(f"{t} = {tok.token_to_id(t)}" for t in missing)
                     + " (as OpenFlamingo's factory.py does)")
    for t in ("<|endoftext|>",) + FLAMINGO_TOKENS:
        if tok.token_to_id(t) is None:
            raise InputError(f"{path}: the tokenizer has no `{t}` token")
    vocab = tok.get_vocab_size(with_added_tokens=True)
    ids = ", ".join(f"{t} {tok.token_to_id(t)}" for t in ("<|endoftext|>",) + FLAMINGO_TOKENS + (PAD_TOKEN,)
                    if tok.token_to_id(t) is not None)
    notes.insert(0, f"vocabulary {vocab} ({ids})")
    return text, vocab, notes


# --------------------------------------------------------------------------------------------
# Configuration: --config over the paper values; fields --config leaves out are inferred from
# the tensors where they determine them.
# --------------------------------------------------------------------------------------------
def check_schema(user: dict) -> None:
    if not isinstance(user, dict):
        raise InputError("--config: not a JSON object")
    for sec, fields in user.items():
        if sec not in PAPER_CONFIG:
            raise InputError(f"--config: unknown section `{sec}` (known: {', '.join(PAPER_CONFIG)})")
        if not isinstance(fields, dict):
            raise InputError(f"--config: section `{sec}` is not an object")
        known = set(PAPER_CONFIG[sec])
        for f in fields:
            if f not in known:
                raise InputError(f"--config: unknown field `{sec}.{f}`")


def _count(tensors: dict, pattern: str):
    idx = {int(m.group(1)) for n in tensors for m in [re.match(pattern, n)] if m}
    return max(idx) + 1 if idx else None


def _shape(tensors: dict, name: str):
    t = tensors.get(name)
    return None if t is None else list(t.shape)


def infer(tensors: dict, mpt_config: dict, tok_vocab) -> dict:
    """(section, field) -> (value, how, rule) for what the tensors (and MPT's config.json) say."""
    out = {}

    def put(sec, field, value, how, rule=False):
        # rule: a convention, not something the tensors determine (never contradicts --config)
        if value is not None:
            out[(sec, field)] = (value, how, rule)

    conv = _shape(tensors, "vision_encoder.visual.conv1.weight")
    pos = _shape(tensors, "vision_encoder.visual.positional_embedding")
    if conv:
        put("vision", "width", conv[0], "conv1 rows")
        put("vision", "patch_size", conv[-1], "conv1 kernel")
        put("vision", "heads", conv[0] // 64, "width / 64, OpenAI's rule (head width 64)", rule=True)
        if pos:
            put("vision", "image_size", conv[-1] * round(math.sqrt(pos[0] - 1)), "patch x sqrt(positions - 1)")
    put("vision", "layers", _count(tensors, r"vision_encoder\.visual\.transformer\.resblocks\.(\d+)\.attn\.in_proj_weight$"),
        "resblock count")
    fc = _shape(tensors, "vision_encoder.visual.transformer.resblocks.0.mlp.c_fc.weight")
    put("vision", "mlp_dim", fc and fc[0], "c_fc rows")
    put("uvformer", "layers", _count(tensors, r"uvformer\.decoder\.layers\.(\d+)\.self_attn\."), "decoder layer count")
    pe = _shape(tensors, "petr.position_encoder.0.weight")
    put("petr", "hidden", pe and pe[0], "position_encoder.0 rows")
    put("perceiver", "layers", _count(tensors, r"perceiver\.layers\.(\d+)\.0\.to_q\.weight$"), "layer count")
    lat = _shape(tensors, "perceiver.latents")
    put("perceiver", "latents", lat and lat[0], "latents rows")
    wte = _shape(tensors, "lang_encoder.transformer.wte.weight")
    put("decoder", "d_model", wte and wte[1], "wte columns")
    nb = _count(tensors, r"lang_encoder\.transformer\.blocks\.(\d+)\.attn\.Wqkv\.weight$")
    nx = _count(tensors, r"lang_encoder\.gated_cross_attn_layers\.(\d+)\.attn\.to_q\.weight$")
    put("decoder", "layers", max([n for n in (nb, nx) if n] or [None]) if (nb or nx) else None,
        "block count" + (f" (MPT blocks {nb}, cross-attention layers {nx})" if nb != nx else ""))
    if tok_vocab is not None:
        put("decoder", "vocab", tok_vocab, "tokenizer size, as resize_token_embeddings(len(tokenizer))")
    up = _shape(tensors, "lang_encoder.transformer.blocks.0.mlp.mlp_up.weight")
    if up and wte:
        put("decoder", "mlp_ratio", up[0] // wte[1], "mlp_up rows / d_model")
    if mpt_config.get("n_heads"):
        put("decoder", "heads", mpt_config["n_heads"], "MPT config.json n_heads")
    if mpt_config.get("alibi_bias_max") is not None:
        put("decoder", "alibi_bias_max", mpt_config["alibi_bias_max"], "MPT config.json alibi_bias_max")
    hh = _shape(tensors, "lm_head.rnn.weight_hh_l0")
    put("policy", "lstm_hidden", hh and hh[1], "weight_hh_l0 columns")
    put("policy", "lstm_layers", _count(tensors, r"lm_head\.rnn\.weight_ih_l(\d+)$"), "LSTM layer count")
    mlp = [n for n in tensors if re.fullmatch(r"lm_head\.actions\.mlp\.\d+\.weight", n)]
    if mlp:
        rows = [tensors[n].shape[0] for n in sorted(mlp, key=lambda n: int(n.split(".")[3]))]
        put("policy", "mlp", rows[:-1], "actions.mlp rows")
    return out


def resolve_config(user: dict, tensors: dict, mpt_config: dict, tok_vocab, hidden_layers) -> tuple:
    cfg = copy.deepcopy(PAPER_CONFIG)
    for sec, fields in user.items():
        cfg[sec].update(copy.deepcopy(fields))
    if hidden_layers:
        cfg["decoder"]["hidden_layers"] = hidden_layers
    if cfg["decoder"]["hidden_layers"] not in HIDDEN_LAYERS:
        raise InputError(f"decoder.hidden_layers `{cfg['decoder']['hidden_layers']}` (use {' or '.join(HIDDEN_LAYERS)})")
    lines, warnings = [], []
    for (sec, field), (value, how, rule) in sorted(infer(tensors, mpt_config, tok_vocab).items()):
        given = field in user.get(sec, {})
        if given:
            if cfg[sec][field] != value and not rule:
                warnings.append(f"--config {sec}.{field} = {cfg[sec][field]!r}, but the inputs say {value!r} ({how})")
        else:
            if cfg[sec][field] != value:
                lines.append(f"{sec}.{field} = {value!r} from the inputs ({how}); paper value {cfg[sec][field]!r}")
            cfg[sec][field] = value
    dc = cfg["decoder"]
    if tok_vocab is not None and tok_vocab > dc["vocab"]:
        warnings.append(f"the tokenizer has {tok_vocab} ids but decoder.vocab is {dc['vocab']}: "
                        "token ids beyond the embedding")
    for key, want in (("attn_qk_ln", True), ("no_bias", True), ("alibi", True)):
        if key in mpt_config and mpt_config[key] != want:
            warnings.append(f"MPT config.json {key} = {mpt_config[key]}: the engine implements {key} = {want}")
    for key, field in (("d_model", "d_model"), ("n_layers", "layers"), ("mlp_ratio", "mlp_ratio")):
        if key in mpt_config and mpt_config[key] != dc[field]:
            warnings.append(f"MPT config.json {key} = {mpt_config[key]}, decoder.{field} = {dc[field]}")
    return cfg, lines, warnings


def config_json(cfg: dict) -> str:
    """The configuration in the documented field order (docs/weights.md)."""
    return json.dumps({sec: {f: cfg[sec][f] for f in fields} for sec, fields in PAPER_CONFIG.items()})


# --------------------------------------------------------------------------------------------
# The output file (the format of reference/make_fixtures.py's writer: sorted metadata, tensors
# sorted by name, header padded with spaces to a multiple of 8 bytes)
# --------------------------------------------------------------------------------------------
ST_DTYPE = {"f32": ("F32", torch.float32), "f16": ("F16", torch.float16)}


def write_safetensors(path: Path, tensors: dict, dtype: str, metadata: dict) -> int:
    code, tdtype = ST_DTYPE[dtype]
    item = torch.empty((), dtype=tdtype).element_size()
    names = sorted(tensors)
    header = {"__metadata__": {k: metadata[k] for k in sorted(metadata)}}
    offset = 0
    for n in names:
        nbytes = tensors[n].numel() * item
        header[n] = {"dtype": code, "shape": list(tensors[n].shape), "data_offsets": [offset, offset + nbytes]}
        offset += nbytes
    h = json.dumps(header, separators=(",", ":")).encode("utf-8")
    h += b" " * (-len(h) % 8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".partial")
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(h)))
        f.write(h)
        for n in names:
            a = tensors[n].detach().to(tdtype).contiguous().numpy()
            f.write(a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes(order="C"))
    os.replace(tmp, path)
    return 8 + len(h) + offset


def check_written(path: Path, tensors: dict, dtype: str, metadata: dict, full: bool) -> None:
    from safetensors import safe_open
    _, tdtype = ST_DTYPE[dtype]
    with safe_open(str(path), framework="pt") as f:
        assert f.metadata() == metadata, "metadata did not survive the round trip"
        assert sorted(f.keys()) == sorted(tensors), "tensor names did not survive the round trip"
        for n in tensors:
            if full:
                assert torch.equal(f.get_tensor(n), tensors[n].to(tdtype)), n
            else:
                assert list(f.get_slice(n).get_shape()) == list(tensors[n].shape), n


# --------------------------------------------------------------------------------------------
def convert(args) -> int:
    if not any((args.finetune, args.pretrain, args.clip, args.mpt)):
        raise InputError("give at least one of --finetune, --pretrain, --clip, --mpt")
    torch.set_num_threads(max(1, min(4, os.cpu_count() or 1)))
    user = {}
    if args.config:
        try:
            user = json.loads(Path(args.config).read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as e:
            raise InputError(f"--config {args.config}: {e}") from e
        check_schema(user)

    # ---- sources --------------------------------------------------------------------------
    sources = []
    if args.finetune:
        sources.append(checkpoint_source("finetune", Path(args.finetune), args.unsafe_pickle))
    if args.pretrain:
        sources.append(checkpoint_source("pretrain", Path(args.pretrain), args.unsafe_pickle))
    if args.clip:
        sources.append(clip_source(Path(args.clip), args.unsafe_pickle))
    mpt_config, special_map, mpt_folder = {}, {}, None
    if args.mpt:
        src = mpt_source(Path(args.mpt), args.unsafe_pickle)
        sources.append(src)
        mpt_folder = mpt_files(Path(args.mpt))[1]
        for fname, target in (("config.json", mpt_config), ("special_tokens_map.json", special_map)):
            p = mpt_folder / fname
            if p.is_file():
                try:
                    target.update(json.loads(p.read_text(encoding="utf-8")))
                except json.JSONDecodeError:
                    src.warnings.append(f"{fname} is not valid JSON: ignored")
    tok_path = Path(args.tokenizer) if args.tokenizer else (mpt_folder / "tokenizer.json" if mpt_folder else None)
    if tok_path is None:
        raise InputError("no tokenizer: pass --mpt (with tokenizer.json) or --tokenizer")
    tok_text, tok_vocab, tok_notes = load_tokenizer(tok_path, special_map)
    tok_label = f"{mpt_folder.name}/tokenizer.json" if not args.tokenizer else tok_path.name

    print(f"{SCRIPT_NAME}: sources, highest precedence first")
    for s in sources:
        print(f"  {s.role:9s} {s.label}: {len(s.tensors)} tensors")
        for n in s.notes:
            print(f"            {n}")
        if s.skipped:
            print(f"            {len(s.skipped)} non-tensor entries ignored: "
                  + ", ".join(f"{n} ({t})" for n, t in s.skipped[:5]) + (" ..." if len(s.skipped) > 5 else ""))
        for w in s.warnings:
            print(f"  WARNING ({s.role}): {w}")
    print(f"  tokenizer {tok_label}: " + "; ".join(tok_notes))

    # ---- merge: the first source that has a tensor wins -------------------------------------
    merged, winner = {}, {}
    for s in sources:
        for n, t in s.tensors.items():
            if n not in merged:
                merged[n], winner[n] = t, s
    taken = {s.role: sum(1 for n in winner if winner[n] is s) for s in sources}
    print("merge: " + ", ".join(f"{n} from {r}" for r, n in taken.items()))
    base_diff, other_diff, equal = [], [], 0
    for s in sources:
        for n, t in s.tensors.items():
            w = winner[n]
            if w is s:
                continue
            if same(merged[n], t):
                equal += 1
            elif s.role in ("clip", "mpt") and n != "lang_encoder.transformer.wte.weight":
                base_diff.append(f"{n} ({s.role}) differs from the {w.role}'s; the {w.role}'s is used")
            else:
                other_diff.append((n, s.role, w.role))
    print(f"  also in a lower-precedence source: {equal} equal, {len(base_diff) + len(other_diff)} different")
    for line in base_diff:
        print(f"  WARNING: {line} (frozen in the authors' training: expected equal)")
    pairs = {}
    for n, lo, hi in other_diff:
        pairs.setdefault((lo, hi), []).append(n)
    for (lo, hi), names in sorted(pairs.items()):
        print(f"  the {hi}'s replaces the {lo}'s ({len(names)}, trained further or resized): "
              + ", ".join(f"{k} {v}" for k, v in component_counts(names).items()))

    # ---- configuration -------------------------------------------------------------------
    cfg, cfg_lines, cfg_warnings = resolve_config(user, merged, mpt_config, tok_vocab, args.hidden_layers)
    print(f"configuration: {'--config ' + Path(args.config).name + ' over ' if args.config else ''}"
          f"the paper values, decoder.hidden_layers = {cfg['decoder']['hidden_layers']}")
    for line in cfg_lines:
        print(f"  {line}")
    for w in cfg_warnings:
        print(f"  WARNING: {w}")
    cjson = config_json(cfg)
    print(f"  {cjson}")
    specs = engine_specs(cfg)

    # MPT's embedding has more rows than the tokenizer (50432 vs 50280): OpenFlamingo's
    # resize_token_embeddings keeps the first rows. Only done when the embedding comes from the
    # base MPT files (the fine-tune's is already resized).
    wte = "lang_encoder.transformer.wte.weight"
    vocab = cfg["decoder"]["vocab"]
    if wte in merged and winner[wte].role == "mpt" and merged[wte].shape[0] > vocab:
        print(f"  {wte}: from the MPT files, {merged[wte].shape[0]} rows cut to the first {vocab} "
              "(resize_token_embeddings(len(tokenizer)))")
        merged[wte] = merged[wte][:vocab]

    occ, occ_lines = occupancy_tensors(sources, cfg)

    # ---- compare with what the engine needs -----------------------------------------------
    missing = [n for n in specs if n not in merged]
    # A unit a source holds only in part is an incomplete file, not a frozen module: its other
    # tensors must not be filled in from a lower-precedence source (stale values).
    incomplete = []
    for s in sources:
        units = {unit(n) for n in specs if n in s.tensors}
        for n in specs:
            if n in merged and n not in s.tensors and unit(n) in units and PRECEDENCE.index(winner[n].role) > PRECEDENCE.index(s.role):
                incomplete.append(f"{n}: not in the {s.role}, which holds the rest of {unit(n)[:-1]} "
                                  f"(the {winner[n].role}'s would be used)")
    misshaped, nonfinite, overflow = [], [], []
    for n, shape in specs.items():
        t = merged.get(n)
        if t is None:
            continue
        if list(t.shape) != shape:
            misshaped.append(f"{n}: {list(t.shape)}, expected {shape} ({winner[n].role})")
        elif not t.is_floating_point():
            misshaped.append(f"{n}: dtype {t.dtype}, expected a float tensor ({winner[n].role})")
        elif not bool(torch.isfinite(t).all()):
            nonfinite.append(f"{n} ({winner[n].role})")
        elif args.dtype == "f16" and float(t.abs().max()) > 65504.0:
            overflow.append(f"{n}: max |x| {float(t.abs().max()):.3g} > 65504 ({winner[n].role})")
    unused, extra = {}, []
    for n in sorted(merged):
        if n in specs or n in occ:
            continue
        why = unused_reason(n, cfg)
        if why:
            unused.setdefault(why, []).append(n)
        else:
            extra.append(f"{n} ({winner[n].role}: {winner[n].origin[n]})")

    print(f"required by the engine: {len(specs)} tensors, "
          f"{sum(t.numel() for n, t in merged.items() if n in specs) / 1e6:.1f} M values")
    for line in occ_lines:
        print(line)
    print(f"missing ({len(missing) + len(incomplete)}):")
    for line in compress(missing) + incomplete:
        print(f"  {line}")
    print(f"mis-shaped ({len(misshaped)}):")
    for line in misshaped:
        print(f"  {line}")
    if nonfinite:
        print(f"non-finite ({len(nonfinite)}):")
        for line in nonfinite:
            print(f"  {line}")
    if overflow:
        print(f"out of f16 range ({len(overflow)}; use --dtype f32):")
        for line in overflow:
            print(f"  {line}")
    print(f"extra ({len(extra)}, not written):")
    for line in extra:
        print(f"  {line}")
    print(f"unused ({sum(len(v) for v in unused.values())}, known, not written):")
    for why, names in unused.items():
        shown = compress(names)
        print(f"  {len(names):4d}  {why}: " + ", ".join(shown[:6]) + (f", ... ({len(shown) - 6} more groups)" if len(shown) > 6 else ""))

    if missing or incomplete or misshaped or nonfinite or overflow:
        print("not written: fix the missing / mis-shaped tensors above (exit status 1)")
        return 1

    # ---- write ---------------------------------------------------------------------------
    out = {n: merged[n] for n in specs}
    out.update(occ)
    out = {n: out[n] for n in sorted(out)}
    parts = [f"{s.role}: {s.label}" for s in sources] + [f"tokenizer: {tok_label}"]
    metadata = {
        "robouniview.format": "weights",
        "robouniview.version": "1",
        "robouniview.config": cjson,
        "robouniview.tokenizer": tok_text,
        "robouniview.converted_from": "; ".join(parts),
        "robouniview.generator": f"{SCRIPT_NAME} (dtype {args.dtype})",
    }
    if args.dry_run:
        print("dry run: nothing written")
        return 0
    path = Path(args.out)
    size = write_safetensors(path, out, args.dtype, metadata)
    check_written(path, out, args.dtype, metadata, full=size < 512e6)
    tok_out = path.parent / "tokenizer.json"
    if tok_out.resolve() != tok_path.resolve():
        tok_out.write_text(tok_text, encoding="utf-8")
    print(f"wrote {path} ({len(out)} tensors, {args.dtype}, {size / 1e6:.2f} MB) and {tok_out}")
    return 0


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="Exit status: 0 written; 1 missing / mis-shaped tensors, nothing "
                                        "written; 2 bad arguments or unreadable inputs.")
    ap.add_argument("--finetune", help="the authors' fine-tune checkpoint (.pth)")
    ap.add_argument("--pretrain", help="the pre-training checkpoint (.pth), for the UVFormer")
    ap.add_argument("--clip", help="OpenAI CLIP ViT-L/14, open_clip state dict (.pt, .bin, .safetensors)")
    ap.add_argument("--mpt", help="MPT-1B Hugging Face folder (weights, tokenizer.json, config.json)")
    ap.add_argument("--tokenizer", help="tokenizer.json (default: the one in --mpt)")
    ap.add_argument("--config", help="engine configuration JSON (default: the paper configuration; "
                                     "fields it leaves out are inferred from the tensors where possible)")
    ap.add_argument("--hidden-layers", choices=HIDDEN_LAYERS,
                    help="decoder.hidden_layers (default: --config's, else before_last)")
    ap.add_argument("--dtype", choices=sorted(ST_DTYPE), default="f32", help="stored precision (default f32)")
    ap.add_argument("--out", required=True, help="output .safetensors; tokenizer.json is written beside it")
    ap.add_argument("--dry-run", action="store_true", help="check and report, write nothing")
    ap.add_argument("--unsafe-pickle", action="store_true",
                    help="allow torch.load(weights_only=False) for files that need it (only for trusted files)")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        return convert(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
