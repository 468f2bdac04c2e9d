#!/usr/bin/env bash
# One prepared check for a GPU machine: adapter info, every fixture verified with each kernel
# tier, the cooperative-matrix matmul kernels against the f64 reference (the bundle's
# kernel-tests), the paper-size step benchmarked per tier with f32 and f16 weights, the ViT and
# decoder matmul shapes, and the PyTorch CUDA baseline (fp32 and fp16 autocast) in the same run;
# one JSON summary at the end. Budget: under 8 minutes; a step that would pass the budget is
# skipped and says so in the summary.
#
#   bash scripts/gpu-check.sh [OUT_DIR]        (default: gpu-check-out/)
#
# Needs `gpu-bundle/` from `scripts/make-gpu-bundle.sh` (the stripped binary, the Vulkan loader
# packages, Python wheels) beside the repository's files; docs/gpu.md explains the parts.
# Environment: TIERS (kernel tiers to force, default "auto gpu gpu-coop"; `auto` lets the runtime
# choose; add `cpu` to time the CPU-adapter kernels on the GPU too), BUDGET_S (default 460),
# PYTHON (default python3), STEPS (bench steps, default 20), MODEL (paper or tiny; tiny is a
# dry run of the script itself on any machine).
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-gpu-check-out}
mkdir -p "$out"
bundle=gpu-bundle
bin=$bundle/robouniview
TIERS=${TIERS:-"auto gpu gpu-coop"}
BUDGET_S=${BUDGET_S:-460}
PYTHON=${PYTHON:-python3}
STEPS=${STEPS:-20}
MODEL=${MODEL:-paper}
start=$SECONDS
log=$out/log.txt
: >"$log"
say() { echo "[$((SECONDS - start))s] $*" | tee -a "$log"; }

if [ ! -x "$bin" ]; then
    echo "error: $bin is missing: build it on a development machine with scripts/make-gpu-bundle.sh" >&2
    exit 1
fi

# The Vulkan loader, when the machine lacks it (the driver's ICD comes with the GPU driver).
if ! ldconfig -p 2>/dev/null | grep -q 'libvulkan\.so\.1'; then
    say "no Vulkan loader: unpacking $bundle/debs"
    for f in "$bundle"/debs/*.deb; do dpkg -x "$f" / ; done
    ldconfig
fi
if ! ls /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json >/dev/null 2>&1; then
    for icd in /usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json /usr/share/nvidia/nvidia_icd.json; do
        if [ -f "$icd" ]; then export VK_DRIVER_FILES=$icd; say "Vulkan ICD: $icd"; break; fi
    done
fi
export XDG_RUNTIME_DIR=${XDG_RUNTIME_DIR:-/tmp/robouniview-xdg-$(id -u)}
mkdir -p -m 700 "$XDG_RUNTIME_DIR"

# Python wheels for the baseline (open_clip and its small needs), into a private folder.
if [ -d "$bundle/wheels" ] && ls "$bundle"/wheels/*.whl >/dev/null 2>&1; then
    "$PYTHON" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --target /tmp/robouniview-site "$bundle"/wheels/*.whl >>"$log" 2>&1 &&
        export PYTHONPATH=/tmp/robouniview-site${PYTHONPATH:+:$PYTHONPATH}
fi

# run NAME SECONDS CMD...: runs CMD with a time limit that also respects the overall budget,
# output to $out/NAME.out; records the exit status (or "skipped") in $out/status.tsv.
run() {
    local name=$1 limit=$2
    shift 2
    local left=$((BUDGET_S - (SECONDS - start)))
    if [ "$left" -lt 15 ]; then
        say "skip $name (budget spent)"
        printf '%s\tskipped\t0\n' "$name" >>"$out/status.tsv"
        return
    fi
    [ "$limit" -gt "$left" ] && limit=$left
    local t0=$SECONDS
    timeout --kill-after=5 "$limit" "$@" >"$out/$name.out" 2>"$out/$name.err"
    local rc=$?
    printf '%s\t%s\t%s\n' "$name" "$rc" "$((SECONDS - t0))" >>"$out/status.tsv"
    say "$name: exit $rc in $((SECONDS - t0)) s"
}
: >"$out/status.tsv"
tier_flag() { [ "$1" = auto ] && return; echo "--kernels $1"; }

run info 60 "$bin" info
# Which cooperative-matrix shape the gpu-coop tier uses here (`tier: gpu-coop (...)`).
run info-gpu-coop 60 "$bin" info --kernels gpu-coop
fixtures=(tests/fixtures/*.safetensors)
for tier in $TIERS; do
    # shellcheck disable=SC2046
    run "verify-$tier" 90 "$bin" verify $(tier_flag "$tier") --weights tests/fixtures/policy_tiny.safetensors "${fixtures[@]}"
done
# The cooperative-matrix kernels (16x16x16 f16 or 8x8x8 f32, whichever the adapter lists) forced
# and as the gpu-coop tier's choice, against the f64 reference on ragged shapes in every weight
# layout, and which kernel each tier picks. Their stderr names the adapter and the shape (or says
# `skipped`); the summary keeps it.
tests_bin=/tmp/robouniview-kernel-tests
if [ -f "$bundle/kernel-tests.gz" ] &&
    { gzip -dc "$bundle/kernel-tests.gz" >"$tests_bin" 2>/dev/null ||
        "$PYTHON" -c 'import gzip, shutil, sys; shutil.copyfileobj(gzip.open(sys.argv[1]), open(sys.argv[2], "wb"))' "$bundle/kernel-tests.gz" "$tests_bin"; } &&
    chmod +x "$tests_bin"; then
    run kernels-gpu-coop 120 "$tests_bin" matmul_gpu_coop_kernels matmul_gpu_tiers_pick --nocapture --test-threads=1
else
    say "no $bundle/kernel-tests.gz: the cooperative-matrix kernel tests are not run (rebuild the bundle)"
fi
# The baseline early, so a spent budget costs engine runs rather than the comparison.
run torch-fp32 100 "$PYTHON" reference/bench_torch.py --device cuda --model "$MODEL" --stage all --steps "$STEPS" --warmup 3 --json
run torch-fp16 100 "$PYTHON" reference/bench_torch.py --device cuda --autocast fp16 --model "$MODEL" --stage all --steps "$STEPS" --warmup 3 --json
for tier in $TIERS; do
    for w in f16 f32; do
        flag=""
        [ "$w" = f16 ] && flag=--weights-f16
        # shellcheck disable=SC2046
        run "bench-$tier-$w" 120 "$bin" bench --model "$MODEL" --steps "$STEPS" --warmup 3 --json $flag $(tier_flag "$tier")
    done
done
# ViT (both cameras: 2 x 257 rows) and decoder (10-token prompt) products.
for shape in 514x1024x3072 514x1024x1024 514x1024x4096 514x4096x1024 10x2048x6144 10x2048x2048 10x2048x8192 10x8192x2048; do
    for tier in $TIERS; do
        # shellcheck disable=SC2046
        run "matmul-$tier-$shape" 30 "$bin" bench --matmul "$shape" --steps 30 --warmup 5 --json --weights-f16 $(tier_flag "$tier")
    done
done

# One JSON summary: every step's status, each JSON output parsed, the verify lines kept.
"$PYTHON" - "$out" "$((SECONDS - start))" <<'PY'
import json, pathlib, sys
out = pathlib.Path(sys.argv[1])
summary = {"wall_s": int(sys.argv[2]), "steps": {}}
for line in (out / "status.tsv").read_text().splitlines():
    name, rc, secs = line.split("\t")
    entry = {"exit": rc, "seconds": int(secs)}
    text = (out / f"{name}.out").read_text() if (out / f"{name}.out").exists() else ""
    try:
        entry["json"] = json.loads(text)
    except ValueError:
        entry["text"] = text[-4000:]
        err = (out / f"{name}.err")
        if (rc not in ("0", "skipped") or name.startswith("kernels")) and err.exists():
            entry["stderr"] = err.read_text()[-2000:]
    summary["steps"][name] = entry
(out / "summary.json").write_text(json.dumps(summary, indent=1))
print(f"wrote {out / 'summary.json'}")
PY
say "done in $((SECONDS - start)) s"
