#!/usr/bin/env python3
"""Tests of reference/convert_checkpoint.py on synthetic checkpoints in the authors' layout.

    python reference/test_convert.py            # runs every test, prints PASS / FAIL / SKIP
    python -m pytest reference/test_convert.py  # the same tests under pytest, if installed

The checkpoints come from make_checkpoint_fixtures.write_checkpoints (the tiny model of
tests/fixtures/policy_tiny.safetensors, saved as the authors' train.py saves it), built once
into a temporary folder. The end-to-end test runs the engine (target/release/robouniview) when
it has been built, and is skipped with a message otherwise.
"""

import json
import os
import subprocess
import sys
import tempfile
import traceback
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import make_checkpoint_fixtures as mcf  # noqa: E402

REPO_ROOT = mcf.REPO_ROOT
ENGINE = REPO_ROOT / "target" / "release" / "robouniview"
EPISODE = REPO_ROOT / "tests" / "fixtures" / "episode_tiny.safetensors"
COMMITTED = REPO_ROOT / "tests" / "fixtures" / "converted"

_STATE = {}


try:  # under pytest, a skip is pytest's; run as a script, our own
    import pytest
    Skipped = pytest.skip.Exception

    def skip(msg):
        pytest.skip(msg)
except ImportError:
    class Skipped(Exception):
        pass

    def skip(msg):
        raise Skipped(msg)


def state() -> dict:
    """Synthetic checkpoints (built once) and the tiny model's tensors."""
    if not _STATE:
        torch.set_num_threads(1)
        tmp = tempfile.TemporaryDirectory(prefix="robouniview_test_convert_")
        paths, model = mcf.write_checkpoints(Path(tmp.name) / "ckpt", seed=0)
        _STATE.update(tmp=tmp, root=Path(tmp.name), paths=paths, model=model, n=0)
    return _STATE


def workdir() -> Path:
    s = state()
    s["n"] += 1
    d = s["root"] / f"case{s['n']}"
    d.mkdir()
    return d


def convert(dtype="f32", **over) -> tuple:
    """Run the converter in-process: (exit status, printed output, output path)."""
    out = workdir() / "out.safetensors"
    over = {("--" + k.replace("_", "-")): v for k, v in over.items()}
    rc, text = mcf.run_converter(mcf.converter_args(state()["paths"], out, dtype, **over))
    return rc, text, out


def modified_checkpoint(which: str, edit) -> Path:
    """A copy of the fine-tune / pre-train checkpoint with edit(model_state_dict) applied."""
    src = state()["paths"][which]
    ckpt = torch.load(src, map_location="cpu", weights_only=True)
    edit(ckpt["model_state_dict"])
    path = workdir() / src.name
    torch.save(ckpt, path)
    return path


def section(text: str, title: str) -> str:
    """The lines of one printed list ("missing (n):" up to the next unindented line)."""
    lines = text.splitlines()
    for i, line in enumerate(lines):
        if line.startswith(title + " ("):
            body = [line]
            for nxt in lines[i + 1:]:
                if not nxt.startswith("  "):
                    break
                body.append(nxt)
            return "\n".join(body)
    raise AssertionError(f"no `{title}` list in the output:\n{text}")


def load(path: Path) -> tuple:
    return mcf.load_fixture(path)


def engine_tensors() -> dict:
    return state()["model"]["engine"]


# --------------------------------------------------------------------------------------------
def test_synthetic_checkpoints_convert_to_policy_tiny():
    rc, text, out = convert()
    assert rc == 0, text
    for title in ("missing", "mis-shaped", "extra"):
        assert section(text, title).startswith(f"{title} (0"), section(text, title)
    got, meta = load(out)
    ref = engine_tensors()
    unused = mcf.expected_unused(ref, state()["model"]["layers"])
    assert set(got) == set(ref) - unused
    for k, v in got.items():
        assert torch.equal(v, ref[k]), k
    assert meta["robouniview.format"] == "weights" and meta["robouniview.version"] == "1"
    assert "finetune: finetune_tiny.pth" in meta["robouniview.converted_from"]
    assert (out.parent / "tokenizer.json").read_bytes() == mcf.TOKENIZER.read_bytes()


def test_committed_fixtures_are_up_to_date():
    for dtype, name in (("f32", mcf.F32_NAME), ("f16", mcf.F16_NAME)):
        committed = COMMITTED / name
        if not committed.exists():
            skip(f"{committed} not written yet (run reference/make_checkpoint_fixtures.py)")
        rc, text, out = convert(dtype)
        assert rc == 0, text
        assert out.read_bytes() == committed.read_bytes(), f"{name} differs from a fresh conversion"


def test_missing_tensor_fails_and_is_named():
    name = "perceiver.layers.1.1.3.weight"     # in no other source
    drop = lambda sd: sd.pop("module." + name)  # noqa: E731
    ft = modified_checkpoint("finetune", drop)
    pt = modified_checkpoint("pretrain", drop)
    rc, text, out = convert(finetune=ft, pretrain=pt)
    assert rc == 1, text
    assert "missing (1):\n  " + name + "\n" in text, text
    assert not out.exists() and "not written" in text


def test_tensor_missing_from_a_complete_module_is_not_filled_in():
    # The pre-train has lm_head too (its older values). A fine-tune holding the rest of lm_head
    # is incomplete, not frozen: the converter names the tensor instead of using the pre-train's.
    name = "lm_head.rnn.weight_hh_l2"
    ft = modified_checkpoint("finetune", lambda sd: sd.pop("module." + name))
    rc, text, out = convert(finetune=ft)
    assert rc == 1, text
    body = section(text, "missing")
    assert f"{name}: not in the finetune, which holds the rest of lm_head (the pretrain's would be used)" in body, body
    assert not out.exists()


def test_missing_under_one_name_or_whole_module_is_fine():
    # The cross-attention layers are stored twice; dropping one name loses nothing. An MPT
    # block missing from the fine-tune as a whole (frozen, as in checkpoints without
    # old_decoder_blocks) comes from the MPT folder.
    def edit(sd):
        sd.pop("module.lang_encoder.transformer.blocks.1.gated_cross_attn_layer.attn.to_q.weight")
        for k in [k for k in sd if k.startswith("module.lang_encoder.old_decoder_blocks.1.")]:
            sd.pop(k)
    ft = modified_checkpoint("finetune", edit)
    pt = modified_checkpoint("pretrain", edit)
    rc, text, out = convert(finetune=ft, pretrain=pt)
    assert rc == 0, text
    got, _ = load(out)
    ref = engine_tensors()
    for k in ("lang_encoder.gated_cross_attn_layers.1.attn.to_q.weight", "lang_encoder.transformer.blocks.1.attn.Wqkv.weight"):
        assert torch.equal(got[k], ref[k]), k
    assert "9 from mpt" in text, text      # ln_f (unused) and block 1's 8 tensors


def test_misshaped_tensor_fails_and_is_named():
    name = "perceiver.layers.0.0.to_q.weight"   # the pre-train has a correct one: no fallback
    ft = modified_checkpoint("finetune", lambda sd: sd.__setitem__("module." + name, torch.zeros(65, 64)))
    rc, text, out = convert(finetune=ft)
    assert rc == 1, text
    body = section(text, "mis-shaped")
    assert name in body and "[65, 64], expected [64, 64]" in body, body
    assert not out.exists()


def test_extra_tensor_is_listed_and_conversion_succeeds():
    ft = modified_checkpoint("finetune", lambda sd: sd.__setitem__("module.frobnicator.weight", torch.ones(3, 3)))
    rc, text, out = convert(finetune=ft)
    assert rc == 0, text
    body = section(text, "extra")
    assert "frobnicator.weight (finetune: module.frobnicator.weight)" in body, body
    got, _ = load(out)
    assert "frobnicator.weight" not in got


def test_dual_name_with_different_values_warns():
    wrapped = "module.lang_encoder.transformer.blocks.0.gated_cross_attn_layer.attn_gate"

    def edit(sd):
        sd[wrapped] = sd[wrapped].clone() + 1.0      # break the sharing, change the value
    ft = modified_checkpoint("finetune", edit)
    rc, text, out = convert(finetune=ft)
    assert rc == 0, text
    assert ("WARNING (finetune): module.lang_encoder.transformer.blocks.0.gated_cross_attn_layer.attn_gate differs "
            "from module.lang_encoder.gated_cross_attn_layers.0.attn_gate") in text, text
    got, _ = load(out)
    name = "lang_encoder.gated_cross_attn_layers.0.attn_gate"
    assert torch.equal(got[name], engine_tensors()[name]), "the name load_state_dict keeps must win"


def test_base_file_differing_from_finetune_warns_and_finetune_wins():
    mpt_dir = workdir() / "mpt_tiny"
    mpt_dir.mkdir()
    src = state()["paths"]["mpt"]
    sd = torch.load(src / "pytorch_model.bin", weights_only=True)
    name = "transformer.blocks.0.mlp.mlp_up.weight"
    sd[name] = sd[name] + 0.5
    torch.save(sd, mpt_dir / "pytorch_model.bin")
    for f in ("tokenizer.json", "config.json"):
        (mpt_dir / f).write_bytes((src / f).read_bytes())
    rc, text, out = convert(mpt=mpt_dir)
    assert rc == 0, text
    assert "WARNING: lang_encoder.transformer.blocks.0.mlp.mlp_up.weight (mpt) differs from the finetune's" in text, text
    got, _ = load(out)
    assert torch.equal(got["lang_encoder." + name], engine_tensors()["lang_encoder." + name])


def test_without_pretrain_the_uvformer_is_missing():
    rc, text, out = convert(pretrain=None)
    assert rc == 1, text
    body = section(text, "missing")
    assert "uvformer.query_embed.weight" in body and "uvformer.decoder.layers.*.self_attn.q_proj.weight [0-1]" in body, body


def test_final_norm_needs_the_last_layer_and_ln_f():
    rc, text, out = convert(hidden_layers="final_norm")
    assert rc == 0, text
    got, meta = load(out)
    ref = engine_tensors()
    for k in ("lang_encoder.transformer.ln_f.weight", "lang_encoder.transformer.blocks.2.attn.Wqkv.weight",
              "lang_encoder.gated_cross_attn_layers.2.ff_gate"):
        assert torch.equal(got[k], ref[k]), k
    assert json.loads(meta["robouniview.config"])["decoder"]["hidden_layers"] == "final_norm"
    # ln_f is frozen, so it comes from the MPT folder
    assert "lang_encoder.transformer.ln_f.weight" not in str(section(text, "unused"))


def test_embedding_from_mpt_is_cut_to_the_tokenizer():
    # freeze_embed: true would leave wte out of both checkpoints.
    drop = lambda sd: sd.pop("module.lang_encoder.transformer.wte.weight")  # noqa: E731
    ft = modified_checkpoint("finetune", drop)
    pt = modified_checkpoint("pretrain", drop)
    rc, text, out = convert(finetune=ft, pretrain=pt)
    assert rc == 0, text
    assert f"{mcf.MPT_ROWS} rows cut to the first 483" in text, text
    got, _ = load(out)
    base = torch.load(state()["paths"]["mpt"] / "pytorch_model.bin", weights_only=True)["transformer.wte.weight"]
    assert torch.equal(got["lang_encoder.transformer.wte.weight"], base[:483])


def test_tokenizer_without_flamingo_tokens_gets_them_added():
    from tokenizers import Tokenizer
    text = mcf.TOKENIZER.read_text(encoding="utf-8")
    j = json.loads(text)
    j["added_tokens"] = [t for t in j["added_tokens"] if t["content"] not in ("<|endofchunk|>", "<image>", "<PAD>")]
    plain = workdir() / "tokenizer.json"
    plain.write_text(json.dumps(j), encoding="utf-8")
    assert Tokenizer.from_file(str(plain)).get_vocab_size(with_added_tokens=True) == 480
    rc, out_text, out = convert(tokenizer=plain)
    assert rc == 0, out_text
    assert "added <|endofchunk|> = 480, <image> = 481, <PAD> = 482" in out_text, out_text
    _, meta = load(out)
    fixed, ref = Tokenizer.from_str(meta["robouniview.tokenizer"]), Tokenizer.from_str(text)
    for s in ("<image>push the pink block to the left<|endofchunk|><|endoftext|>",
              "<image>rotate the blue block right \u2014 gently, cafe\u0301 style<|endofchunk|><|endoftext|>"):
        assert fixed.encode(s, add_special_tokens=False).ids == ref.encode(s, add_special_tokens=False).ids, s


def test_paper_configuration_is_cross_checked_against_the_tensors():
    # Without --config: the paper values, with what the tensors determine inferred. The tiny
    # UVFormer has 4 heads, not the paper's 8, which no tensor count reveals: sampling_offsets
    # has half the rows the paper configuration needs.
    rc, text, out = convert(config=None)
    assert rc == 1, text
    assert "vision.width = 64 from the inputs (conv1 rows); paper value 1024" in text, text
    assert "decoder.layers = 3 from the inputs" in text and "decoder.heads = 4 from the inputs (MPT config.json n_heads)" in text
    body = section(text, "mis-shaped")
    assert "uvformer.decoder.layers.0.cross_attn.sampling_offsets.weight: [320, 64], expected [640, 64]" in body, body


def test_config_contradicting_the_tensors_warns():
    cfg = json.loads(state()["paths"]["config"].read_text())
    cfg["decoder"]["layers"] = 5
    path = workdir() / "config.json"
    path.write_text(json.dumps(cfg))
    rc, text, out = convert(config=path)
    assert rc == 1, text
    assert "WARNING: --config decoder.layers = 5, but the inputs say 3" in text, text
    assert "lang_encoder.transformer.blocks.3.attn.Wqkv.weight" in section(text, "missing")


def test_other_clip_containers():
    # .safetensors, and a TorchScript archive like OpenAI's ViT-L-14.pt (with its integer
    # entries input_resolution / context_length / vocab_size, which are ignored).
    from safetensors.torch import save_file
    sd = torch.load(state()["paths"]["clip"], weights_only=True)
    d = workdir()
    st = d / "clip.safetensors"
    save_file({k: v.contiguous() for k, v in sd.items()}, str(st))
    rc, text, out = convert(clip=st)
    assert rc == 0, text

    class Root(torch.nn.Module):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return x
    root = Root()
    for name, t in sd.items():
        *path, leaf = name.split(".")
        m = root
        for p in path:
            if p not in m._modules:
                m.add_module(p, torch.nn.Module())
            m = m._modules[p]
        m.register_parameter(leaf, torch.nn.Parameter(t.clone()))
    for k, v in (("input_resolution", 56), ("context_length", 8), ("vocab_size", 100)):
        root.register_buffer(k, torch.tensor(v))
    jit = d / "clip_jit.pt"
    torch.jit.save(torch.jit.script(root), str(jit))
    rc, text, out2 = convert(clip=jit)
    assert rc == 0, text
    assert "TorchScript archive" in text, text
    got, _ = load(out2)
    ref_t, _ = load(out)
    assert got.keys() == ref_t.keys() and all(torch.equal(got[k], ref_t[k]) for k in got)


def test_cli_exit_status():
    script = str(Path(__file__).resolve().parent / "convert_checkpoint.py")
    r = subprocess.run([sys.executable, script, "--out", str(workdir() / "x.safetensors")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "give at least one of" in r.stderr, (r.returncode, r.stderr)
    r = subprocess.run([sys.executable, script, "--finetune", str(workdir() / "nope.pth"),
                        "--out", str(workdir() / "x.safetensors")], capture_output=True, text=True)
    assert r.returncode == 2 and "no such file" in r.stderr, (r.returncode, r.stderr)
    out = workdir() / "dry.safetensors"
    r = subprocess.run([sys.executable, script, "--dry-run"] + mcf.converter_args(state()["paths"], out),
                       capture_output=True, text=True)
    assert r.returncode == 0 and "dry run: nothing written" in r.stdout and not out.exists(), r.stdout + r.stderr
    out = workdir() / "cli.safetensors"
    r = subprocess.run([sys.executable, script] + mcf.converter_args(state()["paths"], out, "f16"),
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert out.exists() and (out.parent / "tokenizer.json").exists()


def _engine(args: list) -> subprocess.CompletedProcess:
    if not ENGINE.exists():
        skip(f"{ENGINE} not built (cargo build --release): engine check skipped")
    env = dict(os.environ)
    env.setdefault("XDG_RUNTIME_DIR", tempfile.gettempdir())
    return subprocess.run([str(ENGINE)] + args, capture_output=True, text=True, cwd=REPO_ROOT, env=env, timeout=600)


def test_engine_verifies_the_episode_with_the_converted_weights():
    r = _engine(["verify", "--weights", str(COMMITTED / mcf.F32_NAME), str(EPISODE)])
    assert r.returncode == 0, r.stdout + r.stderr
    assert "all stages within tolerance" in r.stdout, r.stdout


def test_engine_reads_f16_weights():
    # f16 weights move the float stages by about 1e-3 relative (beyond the episode's 1e-4
    # tolerance, so verify exits 1), but the file loads, validates, tokenises identically and
    # makes the same gripper decisions.
    r = _engine(["verify", str(COMMITTED / mcf.F16_NAME)])
    assert r.returncode == 0, r.stdout + r.stderr
    r = _engine(["verify", "--weights", str(COMMITTED / mcf.F16_NAME), str(EPISODE)])
    lines = {ln.split()[1]: ln for ln in r.stdout.splitlines() if ln.strip().startswith(("ok", "FAIL"))}
    assert lines and lines["token_ids"].strip().startswith("ok") and lines["action.gripper"].strip().startswith("ok"), r.stdout
    arm = float(lines["action.arm"].split("max abs")[1].split()[0])
    assert arm < 0.05, lines["action.arm"]


MEDIUM = {  # every size different from the tiny and the paper configuration
    "vision": {"image_size": 42, "patch_size": 14, "width": 48, "layers": 3, "heads": 3, "mlp_dim": 80},
    "uvformer": {"layers": 3, "heads": 3, "points": 2, "z_anchors": 3, "grid": [4, 5],
                 "pc_range": [-0.1, -0.1, 0.3, 0.1, 0.15, 0.6], "voxel": [0.05, 0.05, 0.1]},
    "petr": {"depths": [0.05, 0.1, 0.15], "hidden": 40},
    "perceiver": {"layers": 3, "heads": 3, "dim_head": 8, "latents": 7, "ff_mult": 2},
    "decoder": {"d_model": 40, "heads": 5, "layers": 4, "mlp_ratio": 3, "vocab": 101,
                "cross_heads": 3, "cross_dim_head": 12, "cross_ff_mult": 2},
    "policy": {"lstm_hidden": 24, "lstm_layers": 3, "window": 5, "mlp": [20, 12]},
}


def test_tensor_list_agrees_with_the_engine():
    # The converter's list of required tensors (engine_specs) against the engine's own
    # (the weight code in crates/robouniview/src/internals/model/*.rs, listed by model::tensor_specs): a file with exactly the converter's list must validate, and
    # the engine must count as many tensors as the file holds.
    cc = mcf.cc
    for hidden in cc.HIDDEN_LAYERS:
        cfg, _, _ = cc.resolve_config(MEDIUM, {}, {}, None, hidden)
        specs = cc.engine_specs(cfg)
        gen = torch.Generator().manual_seed(5)
        tensors = {n: torch.randn(shape, generator=gen) for n, shape in specs.items()}
        path = workdir() / f"medium_{hidden}.safetensors"
        cc.write_safetensors(path, tensors, "f32", {"robouniview.format": "weights", "robouniview.version": "1",
                                                    "robouniview.config": cc.config_json(cfg)})
        r = _engine(["verify", str(path)])
        assert r.returncode == 0, r.stdout + r.stderr
        assert f"weights ({len(specs)} tensors)" in r.stdout, (len(specs), r.stdout)


# --------------------------------------------------------------------------------------------
def main() -> int:
    tests = [(n, f) for n, f in globals().items() if n.startswith("test_") and callable(f)]
    failed = 0
    for name, fn in tests:
        try:
            fn()
            print(f"PASS {name}")
        except Skipped as e:
            print(f"SKIP {name}: {e}")
        except Exception:  # noqa: BLE001
            failed += 1
            print(f"FAIL {name}")
            traceback.print_exc()
    print(f"{len(tests) - failed} of {len(tests)} passed or skipped" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
