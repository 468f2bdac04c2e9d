#!/usr/bin/env bash
# Runs the test suite on a fresh machine: installs the software Vulkan adapter (Mesa lavapipe)
# when no Vulkan driver is present, then builds, lints, verifies every committed fixture and runs
# the Rust, C/C++ and Python tests. Honours CARGO_TARGET_DIR (.ci/run points it at a build cache
# outside the clone).
set -euo pipefail
cd "$(dirname "$0")/.."

source scripts/vulkan-driver.sh
target="${CARGO_TARGET_DIR:-$PWD/target}"

# Each step prints its wall time; the total is the last line (the budget is 15 minutes on a
# 2-core machine, the software adapter installed).
suite_start=$(date +%s)
step() {
    local name=$1 start
    shift
    start=$(date +%s)
    echo "==> $name" >&2
    "$@"
    echo "<== $name: $(($(date +%s) - start)) s (suite $(($(date +%s) - suite_start)) s)" >&2
}

step "rustfmt" cargo fmt --all --check
# One build of everything the later steps run (the library, the command, every test and bench
# target), with one set of features: `cargo test`, the C tests and the Python tests reuse it.
step "build" cargo build --workspace --all-targets --release --locked
step "clippy" cargo clippy --workspace --all-targets --release --locked -- -D warnings
# The API documentation builds with every intra-doc link resolved (rustdoc's warnings are errors).
RUSTDOCFLAGS="-D warnings" step "rustdoc" cargo doc --workspace --no-deps --release --locked
step "info" "$target/release/robouniview" info
step "verify" "$target/release/robouniview" verify --weights tests/fixtures/policy_tiny.safetensors tests/fixtures/*.safetensors
step "cargo test" cargo test --workspace --release --locked
step "C and C++" bash scripts/test-c.sh
ROBOUNIVIEW_BIN="$target/release/robouniview" step "python" bash scripts/test-python.sh
echo "test suite: $(($(date +%s) - suite_start)) s" >&2
