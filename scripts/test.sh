#!/usr/bin/env bash
# Runs the test suite on a fresh machine: installs the software Vulkan adapter (Mesa lavapipe)
# when no Vulkan driver is present, then runs `cargo test` and verifies every committed fixture.
set -euo pipefail
cd "$(dirname "$0")/.."

have_vulkan() {
    # grep reads all of ldconfig's output (no -q): an early exit would fail the pipe (pipefail).
    # Either ICD folder may be empty.
    ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null &&
        { compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null || compgen -G '/etc/vulkan/icd.d/*.json' >/dev/null; }
}

if ! have_vulkan; then
    echo "no Vulkan driver found: installing the software adapter (mesa-vulkan-drivers)"
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -q
        apt-get install -y -q --no-install-recommends mesa-vulkan-drivers libvulkan1
    else
        echo "error: install a Vulkan driver (Debian/Ubuntu: sudo apt-get install mesa-vulkan-drivers libvulkan1)" >&2
        exit 1
    fi
fi

# Vulkan loaders warn when this is unset; a private mode-700 folder silences it.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/robouniview-xdg-$(id -u)"
    mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi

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
# target), with one set of features: `cargo test` and the Python tests reuse it.
step "build" cargo build --workspace --all-targets --release --locked
step "clippy" cargo clippy --workspace --all-targets --release --locked -- -D warnings
# The API documentation builds with every intra-doc link resolved (rustdoc's warnings are errors).
RUSTDOCFLAGS="-D warnings" step "rustdoc" cargo doc --workspace --no-deps --release --locked
step "info" ./target/release/robouniview info
step "verify" ./target/release/robouniview verify --weights tests/fixtures/policy_tiny.safetensors tests/fixtures/*.safetensors
step "cargo test" cargo test --workspace --release --locked
step "C and C++" bash scripts/test-c.sh
ROBOUNIVIEW_BIN="$PWD/target/release/robouniview" step "python" bash scripts/test-python.sh
echo "test suite: $(($(date +%s) - suite_start)) s" >&2
