#!/usr/bin/env bash
# The README's first command on a fresh machine: the Vulkan driver when none is present (as the
# test command does), a release build, then `robouniview bench` with the arguments given (none:
# the paper-size model with synthetic weights). Progress goes to standard error, a line per phase.
set -euo pipefail
cd "$(dirname "$0")/.."
source scripts/vulkan-driver.sh
echo "bench.sh: building the release binary (about 9 minutes on 2 cores the first time)" >&2
cargo build --release --locked -p robouniview-cli --bin robouniview
exec "${CARGO_TARGET_DIR:-target}/release/robouniview" bench "$@"
