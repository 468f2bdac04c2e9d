#!/usr/bin/env bash
# Builds what `scripts/gpu-check.sh` needs on a GPU machine that has Python with PyTorch (CUDA)
# but no Rust toolchain and maybe no Vulkan loader, into `gpu-bundle/` (gitignored):
#   gpu-bundle/robouniview       the stripped release binary (x86-64 Linux)
#   gpu-bundle/debs/*.deb        the Vulkan loader and GL/EGL dispatch libraries (Debian amd64)
#   gpu-bundle/wheels/*.whl      Python packages the PyTorch baseline needs beyond torch/numpy
#   gpu-bundle/kernel-tests.gz   the library's integration tests (tests/it), stripped and gzipped
#                                (20 MB -> 5 MB): the matmul kernel tests that need a GPU
# Run it on a development machine (Debian/Ubuntu with apt and pip), then copy the repository with
# `gpu-bundle/` to the GPU machine (under 64 MiB together) and run `bash scripts/gpu-check.sh`.
# docs/gpu.md explains each part.
set -euo pipefail
cd "$(dirname "$0")/.."
out=gpu-bundle
rm -rf "$out"
mkdir -p "$out/debs" "$out/wheels"

target=${CARGO_TARGET_DIR:-target}
cargo build --release --locked -p robouniview-cli
strip -o "$out/robouniview" "$target/release/robouniview"
echo "binary: $(du -h "$out/robouniview" | cut -f1)"
# The integration tests' binary, found by cargo's own report of what it built.
tests=$(cargo test --release --locked -p robouniview --test it --no-run --message-format=json |
    python3 -c 'import json, sys
for line in sys.stdin:
    m = json.loads(line)
    if m.get("reason") == "compiler-artifact" and m.get("executable") and m["target"]["name"] == "it":
        print(m["executable"])')
strip -o "$out/kernel-tests" "$tests"
gzip -9 "$out/kernel-tests"
echo "kernel tests: $(du -h "$out/kernel-tests.gz" | cut -f1)"

# The Vulkan loader: the GPU's driver ships its ICD, but container images often lack libvulkan.
lists=$(mktemp -d)
apt_opts=(-o APT::Architecture=amd64 -o APT::Architectures=amd64 -o Dir::State::Lists="$lists")
mkdir -p "$lists/partial"
apt-get "${apt_opts[@]}" update -q >/dev/null
(cd "$out/debs" && apt-get "${apt_opts[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 libgles2 >/dev/null)
rm -rf "$lists"

# open_clip (the reference ViT) and its small pure-Python needs; torch, numpy, Pillow and
# safetensors are expected on the GPU machine.
py=(--no-deps --only-binary=:all: --python-version 3.12 --implementation cp
    --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64)
python3 -m pip download -q "${py[@]}" -d "$out/wheels" \
    open-clip-torch==4.3.0 timm==1.0.31 ftfy==6.3.1 wcwidth==0.9.6 regex==2026.12.10 einops==0.8.2 einops-exts==0.0.4
du -sh "$out"
