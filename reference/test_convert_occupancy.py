#!/usr/bin/env python3
"""Tests of the occupancy decoder's path through reference/convert_checkpoint.py.

    python reference/test_convert_occupancy.py   # PASS / FAIL / SKIP per test

The synthetic checkpoints of test_convert.py get the occupancy decoder of
tests/fixtures/occupancy_tiny.safetensors (the authors' module layout, ``module.`` prefix,
``num_batches_tracked`` included) in the pre-training checkpoint, and, as the authors'
get_checkpoint keeps buffers of frozen modules, other BatchNorm buffers in the fine-tune. The
engine tests run target/release/robouniview when it has been built.
"""

import subprocess
import sys
import traceback
from pathlib import Path

import torch
from safetensors import safe_open

sys.path.insert(0, str(Path(__file__).resolve().parent))
import test_convert as tc  # noqa: E402

FIXTURE = tc.REPO_ROOT / "tests" / "fixtures" / "occupancy_tiny.safetensors"


def decoder() -> dict:
    with safe_open(str(FIXTURE), framework="pt") as f:
        return {k: f.get_tensor(k) for k in f.keys() if k.startswith(("Upsample2d_3d.", "occ_decoder."))}


def with_decoder(drop=None) -> dict:
    """Paths of the checkpoints with the decoder added (minus `drop`)."""
    occ = decoder()

    def add_params(sd):
        for k in [k for k in sd if "Upsample2d_3d" in k or "occ_decoder" in k]:
            del sd[k]  # the synthetic placeholder head
        for k, v in occ.items():
            if k != drop:
                sd["module." + k] = v.clone()
            if k.endswith("running_var"):
                sd["module." + k[: -len("running_var")] + "num_batches_tracked"] = torch.tensor(5)

    def add_buffers(sd):
        for k, v in occ.items():
            if k.endswith(("running_mean", "running_var")):
                sd["module." + k] = v + 0.5
    paths = dict(tc.state()["paths"])
    paths["pretrain"] = tc.modified_checkpoint("pretrain", add_params)
    paths["finetune"] = tc.modified_checkpoint("finetune", add_buffers)
    return paths


def convert(paths) -> tuple:
    out = tc.workdir() / "out.safetensors"
    rc, text = tc.mcf.run_converter(tc.mcf.converter_args(paths, out, "f32"))
    return rc, text, out


def test_decoder_is_written_from_the_pretrain_under_the_authors_names():
    rc, text, out = convert(with_decoder())
    assert rc == 0, text
    assert "occupancy decoder: 66 tensors from the pretrain (in 64, channels 8, z 4, out 4), written" in text, text
    assert "the finetune's copies of 26 decoder tensors differ" in text, text
    occ = decoder()
    with safe_open(str(out), framework="pt") as f:
        names = set(f.keys())
        for k, v in occ.items():
            assert k in names, k
            assert torch.equal(f.get_tensor(k), v), f"{k}: not the pretrain's value"
    assert not any(n.endswith("num_batches_tracked") for n in names)
    assert "occupancy" not in tc.section(text, "extra"), text


def test_incomplete_decoder_warns_and_the_policy_is_still_written():
    rc, text, out = convert(with_decoder(drop="occ_decoder.Conv3d_2.3.weight"))
    assert rc == 0, text
    assert "WARNING: occupancy decoder in the pretrain not written" in text and "occ_decoder.Conv3d_2.3.weight: missing" in text, text
    with safe_open(str(out), framework="pt") as f:
        assert not any(k.startswith("occ_decoder.") for k in f.keys())


def test_without_the_decoder_nothing_changes():
    rc, text, _ = tc.convert()
    assert rc == 0, text
    assert "occupancy decoder: not in the inputs" in text, text


def test_engine_draws_the_converted_decoder():
    if not tc.ENGINE.exists():
        tc.skip(f"{tc.ENGINE} not built")
    rc, text, out = convert(with_decoder())
    assert rc == 0, text
    png = out.with_suffix(".png")
    r = subprocess.run([str(tc.ENGINE), "view", "--weights", str(out), "--episode", str(tc.EPISODE), "--step", "2",
                        "--out", str(png)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "occupancy: 80 x 80 x 16 voxels" in r.stdout, r.stdout
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def main() -> int:
    tests = [(n, f) for n, f in globals().items() if n.startswith("test_") and callable(f)]
    failed = 0
    for name, fn in tests:
        try:
            fn()
            print(f"PASS {name}")
        except tc.Skipped as e:
            print(f"SKIP {name}: {e}")
        except Exception:  # noqa: BLE001
            failed += 1
            print(f"FAIL {name}")
            traceback.print_exc()
    print(f"{len(tests) - failed} of {len(tests)} passed or skipped" + (f", {failed} failed" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
