#!/usr/bin/env python3
"""Synthetic checkpoints in the authors' layout, converted with ``convert_checkpoint.py``.

    python reference/make_checkpoint_fixtures.py [--seed 0] [--out tests/fixtures/converted]
                                                 [--checkpoints DIR]

1. Builds the tiny RoboUniView model exactly as ``make_policy_fixture.py`` does (same builder
   functions and seeds; the decoder sub-seed is read from ``policy_tiny.safetensors``), and
   checks that its tensors equal ``tests/fixtures/policy_tiny.safetensors`` bit for bit.
2. Writes, into ``--checkpoints`` (default: a temporary folder, removed afterwards), the files a
   lab gets from the authors' release, in the authors' layout:
   * ``finetune_tiny.pth``: ``{"epoch", "model_state_dict", "optimizer_state_dict",
     "lr_scheduler_state_dict"}``. The model state dict comes from a module tree shaped like the
     authors' ``MPTFlamingo`` inside DDP (``module.``), with OpenFlamingo's ``init_flamingo``
     wiring (``old_decoder_blocks``, ``gated_cross_attn_layers``, ``transformer.blocks.N`` =
     ``FlamingoLayer(gated_cross_attn_layer, decoder_layer)``), the fine-tune's
     ``requires_grad`` settings (``factory.py`` with ``train_uvformer: false``) and the
     authors' ``get_checkpoint``, run as written: ``state_dict()``, then every frozen parameter
     deleted under the name ``named_parameters()`` gives it. So the CLIP encoder, the UVFormer,
     ``ln_f`` and the occupancy head's parameters are gone, the MPT blocks remain only as
     ``old_decoder_blocks.N``, the cross-attention layers are there under two names, and the
     occupancy head's BatchNorm buffers survive (buffers are not parameters).
   * ``pretrain_tiny.pth``: the same for the pre-training (``train_uvformer: true``) with the
     older attribute names ``bevformer`` and ``bev2vision``; the tensors the fine-tune trained
     further (alignment layer, PETR, perceiver, cross-attention, wte, lm_head) hold other values.
   * ``clip_tiny.pt``: an open_clip ``CLIP`` state dict (``visual.*`` = the tiny ViT, plus a
     small text tower).
   * ``mpt_tiny/``: ``pytorch_model.bin`` (MosaicGPT names ``transformer.*``: a 512-row ``wte``
     with other values, as MPT's 50432 rows before OpenFlamingo's resize, all blocks, ``ln_f``),
     ``config.json`` and ``tokenizer.json`` (= ``weights/tokenizer_tiny.json``).
3. Runs the converter on them (f32 and f16) and writes ``policy_tiny_converted.safetensors``,
   ``policy_tiny_converted_f16.safetensors`` and ``tokenizer.json`` under ``--out``, then checks:
   every tensor of the f32 file equals the one of ``policy_tiny.safetensors`` bit for bit, the
   tensors it leaves out are exactly the known-unused ones, the f16 file holds the same tensors
   rounded to f16, the configuration and tokenizer equal ``policy_tiny``'s, two conversions give
   the same bytes, and the bytes equal ``make_fixtures.save_safetensors``' for the same tensors.
"""

import argparse
import contextlib
import hashlib
import io
import json
import shutil
import sys
import tempfile
from collections import OrderedDict
from pathlib import Path

import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
import convert_checkpoint as cc  # noqa: E402
import make_decoder_fixtures as mdf  # noqa: E402
import make_fixtures as mf  # noqa: E402
import make_policy_fixture as mpf  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parent.parent
POLICY_FIXTURE = REPO_ROOT / "tests" / "fixtures" / "policy_tiny.safetensors"
TOKENIZER = REPO_ROOT / "weights" / "tokenizer_tiny.json"
F32_NAME = "policy_tiny_converted.safetensors"
F16_NAME = "policy_tiny_converted_f16.safetensors"
MPT_ROWS = 512   # the tiny "MPT" embedding before the resize (MPT-1B: 50432 rows)


# --------------------------------------------------------------------------------------------
# The tiny model (make_policy_fixture.py's builders and seeds)
# --------------------------------------------------------------------------------------------
def load_fixture(path: Path) -> tuple:
    from safetensors import safe_open
    with safe_open(str(path), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys()}, f.metadata()


def decoder_sub_seed(seed: int) -> int:
    """The decoder sub-seed policy_tiny.safetensors was drawn with ("vision S, decoder D")."""
    if POLICY_FIXTURE.exists():
        _, meta = load_fixture(POLICY_FIXTURE)
        s = meta.get("robouniview.seed", "")
        parts = dict(p.strip().split(" ") for p in s.split(",") if p.strip())
        if int(parts.get("vision", -1)) == seed and "decoder" in parts:
            return int(parts["decoder"])
    return seed * 1000


def build_model(seed: int) -> dict:
    """The tiny model's tensors under the engine's names, its configuration and tokenizer."""
    from tokenizers import Tokenizer
    tok_text = TOKENIZER.read_text(encoding="utf-8")
    tok = Tokenizer.from_str(tok_text)
    vocab = tok.get_vocab_size(with_added_tokens=True)
    vit, fusion = mpf.build_vision(seed)
    cfg = dict(mdf.DECODER, vocab=vocab)
    sub_seed = decoder_sub_seed(seed)
    lang, head = mdf.build(cfg, mdf.POLICY, tok.token_to_id("<image>"), sub_seed)
    config = {"vision": mf.TINY, "uvformer": mf.UV_TINY, "petr": mf.PETR_TINY,
              "perceiver": mf.PERCEIVER_TINY, "cameras": mf.CAMERAS, "decoder": cfg, "policy": mdf.POLICY}
    parts = {
        "vit": OrderedDict((k, v.detach().clone()) for k, v in vit.state_dict().items()),
        "fusion": OrderedDict((k, v.detach().clone()) for k, v in fusion.state_dict().items()),
        "lang": OrderedDict((k, v.detach().clone()) for k, v in lang.state_dict().items()),
        "head": OrderedDict((k, v.detach().clone()) for k, v in head.state_dict().items()),
    }
    engine = {mf.WEIGHT_PREFIX + k: v for k, v in parts["vit"].items()}
    engine.update(parts["fusion"])
    engine.update({"lang_encoder." + k: v for k, v in parts["lang"].items()})
    engine.update({"lm_head." + k: v for k, v in parts["head"].items()})
    return {"parts": parts, "engine": engine, "config": config, "tokenizer": tok_text,
            "sub_seed": sub_seed, "layers": cfg["layers"]}


def check_against_policy_fixture(engine: dict) -> dict:
    want, meta = load_fixture(POLICY_FIXTURE)
    assert sorted(want) == sorted(engine), "the tiny model's tensor names differ from policy_tiny's"
    for k, v in want.items():
        assert engine[k].dtype == v.dtype and torch.equal(engine[k], v), k
    print(f"  the rebuilt tiny model equals {POLICY_FIXTURE.name} ({len(want)} tensors, bit for bit)")
    return meta


# --------------------------------------------------------------------------------------------
# The authors' module tree and get_checkpoint
# --------------------------------------------------------------------------------------------
def module_from(flat: "OrderedDict") -> nn.Module:
    """A module tree whose state_dict() has exactly these names (registration order kept)."""
    root = nn.Module()
    for name, t in flat.items():
        *path, leaf = name.split(".")
        m = root
        for p in path:
            if p not in m._modules:
                m.add_module(p, nn.Module())
            m = m._modules[p]
        m.register_parameter(leaf, nn.Parameter(t.detach().clone()))
    return root


def open_clip_model(vit_sd: dict) -> nn.Module:
    """open_clip's CLIP with the tiny ViT as `visual` and a small text tower."""
    from open_clip.model import CLIP, CLIPTextCfg, CLIPVisionCfg
    t = mf.TINY
    torch.manual_seed(4242)
    clip = CLIP(embed_dim=512,
                vision_cfg=CLIPVisionCfg(layers=t["layers"], width=t["width"], head_width=t["width"] // t["heads"],
                                         mlp_ratio=t["mlp_dim"] / t["width"], patch_size=t["patch_size"],
                                         image_size=t["image_size"]),
                text_cfg=CLIPTextCfg(context_length=8, vocab_size=100, width=32, heads=2, layers=1),
                quick_gelu=True)
    clip.visual.load_state_dict(vit_sd)
    return clip


def split_lang(lang_sd: dict, layers: int) -> tuple:
    mpt = OrderedDict((k, v) for k, v in lang_sd.items() if k.startswith("transformer."))
    cross = OrderedDict()
    for i in range(layers):
        p = f"gated_cross_attn_layers.{i}."
        cross.update((k[len("gated_cross_attn_layers."):], v) for k, v in lang_sd.items() if k.startswith(p))
    return mpt, cross


def flamingo_lang_encoder(mpt: dict, cross: dict, layers: int) -> nn.Module:
    """MosaicGPT's module tree after OpenFlamingo's init_flamingo (RoboFlamingo's flamingo_lm.py):
    self.old_decoder_blocks = transformer.blocks; self.gated_cross_attn_layers = [...];
    transformer.blocks = [FlamingoLayer(gated_cross_attn_layer, decoder_layer)]."""
    lang = module_from(mpt)                       # transformer.{wte, blocks.N, ln_f}
    blocks = lang.transformer._modules["blocks"]
    lang.add_module("old_decoder_blocks", blocks)
    lang.add_module("gated_cross_attn_layers", module_from(cross))
    flamingo = nn.Module()
    for i in range(layers):
        layer = nn.Module()
        layer.add_module("gated_cross_attn_layer", lang.gated_cross_attn_layers._modules[str(i)])
        layer.add_module("decoder_layer", blocks._modules[str(i)])
        flamingo.add_module(str(i), layer)
    lang.transformer._modules["blocks"] = flamingo  # setattr_recursive: same slot in the ModuleDict
    return lang


def occupancy_head() -> tuple:
    torch.manual_seed(777)
    occ = nn.Module()
    occ.add_module("conv", nn.Conv3d(4, 4, 1))
    occ.add_module("bn", nn.BatchNorm3d(4))
    up = nn.Module()
    up.add_module("conv", nn.Conv2d(mf.TINY["width"], 8, 1))
    return up, occ


def authors_model(parts: dict, layers: int, clip: nn.Module, old_names: bool, perturb: bool) -> nn.Module:
    """MPTFlamingo's attributes in its registration order (robouniview_mpt.py): uvformer,
    alignment_layer, petr, Upsample2d_3d, occ_decoder, vision_encoder, perceiver, lang_encoder,
    lm_head. ``old_names``: bevformer / bev2vision. ``perturb``: other values for the tensors the
    fine-tune trains further (a pre-training checkpoint's)."""
    gen = torch.Generator().manual_seed(99)

    def maybe(sd):
        if not perturb:
            return sd
        return OrderedDict((k, v + 0.01 * torch.randn(v.shape, generator=gen)) for k, v in sd.items())

    fusion = parts["fusion"]
    sub = lambda p: OrderedDict((k[len(p):], v) for k, v in fusion.items() if k.startswith(p))  # noqa: E731
    model = nn.Module()
    model.add_module("bevformer" if old_names else "uvformer", module_from(sub("uvformer.")))
    model.add_module("bev2vision" if old_names else "alignment_layer", module_from(maybe(sub("alignment_layer."))))
    model.add_module("petr", module_from(maybe(sub("petr."))))
    up, occ = occupancy_head()
    model.add_module("Upsample2d_3d", up)
    model.add_module("occ_decoder", occ)
    model.add_module("vision_encoder", clip)
    model.add_module("perceiver", module_from(maybe(sub("perceiver."))))
    mpt, cross = split_lang(parts["lang"], layers)
    if perturb:
        mpt["transformer.wte.weight"] = maybe({"w": mpt["transformer.wte.weight"]})["w"]
    model.add_module("lang_encoder", flamingo_lang_encoder(mpt, maybe(cross), layers))
    model.add_module("lm_head", module_from(maybe(parts["head"])))
    return model


def set_trainable(model: nn.Module, pretrain: bool) -> None:
    """factory.py: model.requires_grad_(False), then (train_uvformer: pre-training only) uvformer,
    occ_decoder, Upsample2d_3d; alignment_layer; petr; gated_cross_attn_layers; perceiver; the
    input embedding (freeze_embed: false); lm_head."""
    model.requires_grad_(False)
    names = ["alignment_layer", "bev2vision", "petr", "perceiver", "lm_head"]
    if pretrain:
        names += ["uvformer", "bevformer", "occ_decoder", "Upsample2d_3d"]
    for n in names:
        if n in model._modules:
            model._modules[n].requires_grad_(True)
    model.lang_encoder.gated_cross_attn_layers.requires_grad_(True)
    model.lang_encoder.transformer.wte.requires_grad_(True)


def get_checkpoint(model: nn.Module) -> dict:
    """robouniview/train/train_utils.py, as written."""
    state_dict = model.state_dict()
    for name, p in model.named_parameters():
        if not p.requires_grad and "normalizer" not in name:
            del state_dict[name]
    return state_dict


class DDP(nn.Module):
    """What DistributedDataParallel adds to the names: `module.`."""

    def __init__(self, module):
        super().__init__()
        self.module = module


def training_checkpoint(model: nn.Module, epoch: int) -> dict:
    ddp = DDP(model)
    # An optimizer state with moments, as after training; stepped on copies so that the
    # model's values stay as built.
    params = [nn.Parameter(p.detach().clone()) for p in ddp.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.1)
    for p in params:
        p.grad = torch.zeros_like(p)
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    return {"epoch": epoch, "model_state_dict": get_checkpoint(ddp),
            "optimizer_state_dict": opt.state_dict(), "lr_scheduler_state_dict": sched.state_dict()}


def write_checkpoints(folder: Path, seed: int = 0, model: dict = None) -> dict:
    """The authors' files for the tiny model. Returns their paths and the model."""
    model = model or build_model(seed)
    parts, layers = model["parts"], model["layers"]
    folder.mkdir(parents=True, exist_ok=True)
    clip = open_clip_model(parts["vit"])

    ft_model = authors_model(parts, layers, clip, old_names=False, perturb=False)
    set_trainable(ft_model, pretrain=False)
    ft = training_checkpoint(ft_model, epoch=19)
    pt_model = authors_model(parts, layers, clip, old_names=True, perturb=True)
    set_trainable(pt_model, pretrain=True)
    pt = training_checkpoint(pt_model, epoch=59)

    paths = {"finetune": folder / "finetune_tiny.pth", "pretrain": folder / "pretrain_tiny.pth",
             "clip": folder / "clip_tiny.pt", "mpt": folder / "mpt_tiny", "config": folder / "config_tiny.json"}
    torch.save(ft, paths["finetune"])
    torch.save(pt, paths["pretrain"])
    torch.save(clip.state_dict(), paths["clip"])

    mpt, _ = split_lang(parts["lang"], layers)
    gen = torch.Generator().manual_seed(1234)
    d = mpt["transformer.wte.weight"].shape[1]
    mpt["transformer.wte.weight"] = 0.02 * torch.randn(MPT_ROWS, d, generator=gen)
    paths["mpt"].mkdir(exist_ok=True)
    torch.save(mpt, paths["mpt"] / "pytorch_model.bin")
    shutil.copyfile(TOKENIZER, paths["mpt"] / "tokenizer.json")
    dc = model["config"]["decoder"]
    (paths["mpt"] / "config.json").write_text(json.dumps({
        "architectures": ["MosaicGPT"], "model_type": "mosaic_gpt", "d_model": dc["d_model"],
        "n_heads": dc["heads"], "n_layers": dc["layers"], "mlp_ratio": dc["mlp_ratio"],
        "vocab_size": MPT_ROWS, "alibi": True, "alibi_bias_max": dc["alibi_bias_max"],
        "attn_qk_ln": True, "no_bias": True, "low_precision_layernorm": True}, indent=2) + "\n")
    paths["config"].write_text(json.dumps(model["config"]) + "\n")
    model["checkpoints"] = {"finetune": ft["model_state_dict"], "pretrain": pt["model_state_dict"],
                            "clip": clip.state_dict(), "mpt": mpt}
    return paths, model


def converter_args(paths: dict, out: Path, dtype: str = "f32", **over) -> list:
    args = {"--finetune": paths["finetune"], "--pretrain": paths["pretrain"], "--clip": paths["clip"],
            "--mpt": paths["mpt"], "--config": paths["config"], "--dtype": dtype, "--out": out}
    args.update(over)
    argv = []
    for k, v in args.items():
        if v is not None:
            argv += [k, str(v)]
    return argv


def run_converter(argv: list) -> tuple:
    """(exit status, printed output) of convert_checkpoint.main(argv)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        rc = cc.main(argv)
    return rc, buf.getvalue()


# --------------------------------------------------------------------------------------------
def expected_unused(engine: dict, layers: int) -> set:
    last = layers - 1
    return {k for k in engine if k in (
        "vision_encoder.visual.ln_post.weight", "vision_encoder.visual.ln_post.bias", "vision_encoder.visual.proj",
        "uvformer.cam_level_embed", "uvformer.feat_level_embed", "lang_encoder.transformer.ln_f.weight")
        or any(f".{n}." in k for n in ("norm1", "norm3", "linear1", "linear2"))
        or k.startswith((f"lang_encoder.transformer.blocks.{last}.", f"lang_encoder.gated_cross_attn_layers.{last}."))}


def check_layout(model: dict) -> None:
    """The synthetic fine-tune holds what docs/model.md §9 says the released ones hold."""
    ft = model["checkpoints"]["finetune"]
    names = list(ft)
    assert all(n.startswith("module.") for n in names)
    for p in ("module.vision_encoder.", "module.uvformer.", "module.lang_encoder.transformer.ln_f."):
        assert not any(n.startswith(p) for n in names), p
    assert not any(".decoder_layer." in n for n in names)
    assert any(n.startswith("module.lang_encoder.old_decoder_blocks.") for n in names)
    assert any(".gated_cross_attn_layer." in n for n in names)
    assert any(n.startswith("module.lang_encoder.gated_cross_attn_layers.") for n in names)
    assert any(n.startswith("module.occ_decoder.bn.") for n in names)          # buffers survive
    pt = model["checkpoints"]["pretrain"]
    assert any(n.startswith("module.bevformer.") for n in pt) and any(n.startswith("module.bev2vision.") for n in pt)
    print(f"  fine-tune: {len(ft)} entries (no vision_encoder, uvformer, ln_f or decoder_layer; "
          f"old_decoder_blocks, both cross-attention names, occ_decoder.bn buffers); pre-train: {len(pt)} entries "
          "(bevformer, bev2vision)")


def make(seed: int, out: Path, ckpt_dir: Path) -> int:
    print(f"{Path(__file__).name}: seed {seed}")
    model = build_model(seed)
    meta = check_against_policy_fixture(model["engine"])
    paths, model = write_checkpoints(ckpt_dir, seed, model)
    check_layout(model)
    for k in ("finetune", "pretrain", "clip"):
        print(f"  wrote {paths[k]} ({paths[k].stat().st_size / 1e6:.2f} MB)")
    print(f"  wrote {paths['mpt']}/{{pytorch_model.bin, config.json, tokenizer.json}}, {paths['config']}")

    f32, f16 = out / F32_NAME, out / F16_NAME
    for dtype, path in (("f32", f32), ("f16", f16)):
        rc, text = run_converter(converter_args(paths, path, dtype))
        print(f"\n$ python reference/convert_checkpoint.py {' '.join(converter_args(paths, path.name, dtype))}")
        print(text.rstrip())
        assert rc == 0, f"the converter failed ({rc})"

    print("\nchecks:")
    engine = model["engine"]
    got, gmeta = load_fixture(f32)
    unused = expected_unused(engine, model["layers"])
    assert set(got) == set(engine) - unused, sorted(set(got) ^ (set(engine) - unused))
    for k, v in got.items():
        assert v.dtype == torch.float32 and torch.equal(v, engine[k]), k
    print(f"  {F32_NAME}: {len(got)} tensors, each equal to {POLICY_FIXTURE.name}'s bit for bit; "
          f"the other {len(unused)} of its {len(engine)} are the known-unused ones (ln_post, proj, "
          "norm1/norm3/linear1/linear2, level embeddings, the last decoder layer, ln_f)")
    h16, m16 = load_fixture(f16)
    assert set(h16) == set(got)
    for k, v in h16.items():
        assert v.dtype == torch.float16 and torch.equal(v, engine[k].to(torch.float16)), k
    err = max(float(((h16[k].float() - engine[k]).abs().max()) / engine[k].abs().max().clamp_min(1e-30)) for k in h16)
    print(f"  {F16_NAME}: the same tensors rounded to f16 (max relative error per tensor {err:.1e})")
    want_cfg = json.loads(cc.config_json(cc.resolve_config(json.loads(meta["robouniview.config"]), {}, {}, None, None)[0]))
    for m in (gmeta, m16):
        assert json.loads(m["robouniview.config"]) == want_cfg
        assert m["robouniview.tokenizer"] == meta["robouniview.tokenizer"] == TOKENIZER.read_text(encoding="utf-8")
        assert m["robouniview.format"] == "weights" and m["robouniview.version"] == "1"
    assert (out / "tokenizer.json").read_bytes() == TOKENIZER.read_bytes()
    print("  configuration = policy_tiny's with every field written out (petr.image_size, fov_deg: the defaults); "
          "tokenizer = policy_tiny's; tokenizer.json beside them = weights/tokenizer_tiny.json")
    print(f"  converted_from: {gmeta['robouniview.converted_from']}")

    with tempfile.TemporaryDirectory() as tmp:
        again = Path(tmp) / F32_NAME
        rc, _ = run_converter(converter_args(paths, again, "f32"))
        assert rc == 0 and again.read_bytes() == f32.read_bytes(), "two conversions differ"
        ref = Path(tmp) / "ref.safetensors"
        mf.save_safetensors({k: v.numpy() for k, v in got.items()}, ref, gmeta)
        assert ref.read_bytes() == f32.read_bytes(), "the converter's writer differs from make_fixtures.save_safetensors"
    print("  two conversions give the same bytes, equal to make_fixtures.save_safetensors' for the same tensors")

    print()
    for p in (f32, f16):
        size = p.stat().st_size
        assert size < 4e6, (p, size)
        print(f"{p} {size / 1e6:.2f} MB md5 {hashlib.md5(p.read_bytes()).hexdigest()}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="tests/fixtures/converted",
                    help="where the converted files go; a relative path is taken from the repository root")
    ap.add_argument("--checkpoints", help="keep the synthetic checkpoints in this folder (default: a temporary one)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if not out.is_absolute():
        out = REPO_ROOT / out
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    if args.checkpoints:
        return make(args.seed, out, Path(args.checkpoints))
    with tempfile.TemporaryDirectory(prefix="robouniview_ckpt_") as tmp:
        return make(args.seed, out, Path(tmp))


if __name__ == "__main__":
    sys.exit(main())
