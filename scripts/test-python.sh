#!/usr/bin/env bash
# The Python package (crates/robouniview-py): builds the abi3 wheel with maturin, installs it
# into its own venv (.venv-py at the repository root, created here) and runs the Python tests
# with pytest. Called at the end of scripts/test.sh; runs alone too. Needs python3 (3.9 or
# later, with venv) and the Rust toolchain; the test tools come pinned from the registry.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3}"
VENV="${ROBOUNIVIEW_PY_VENV:-.venv-py}"
if [ ! -x "$VENV/bin/python" ]; then
    "$PYTHON" -m venv "$VENV" || {
        echo "error: '$PYTHON -m venv' failed (Debian/Ubuntu: apt-get install python3-venv)" >&2
        exit 1
    }
fi
# The venv's commands first: pip's build step runs the venv's maturin.
export VIRTUAL_ENV="$(cd "$VENV" && pwd)"
export PATH="$VIRTUAL_ENV/bin:$PATH"
pip() { python -m pip --disable-pip-version-check "$@"; }

pip install --quiet -r crates/robouniview-py/requirements-test.txt
# PyBullet (optional): its checks of the CALVIN camera code are skipped without it. A prebuilt
# wheel or nothing; ROBOUNIVIEW_TEST_PYBULLET=0 skips the install.
if [ "${ROBOUNIVIEW_TEST_PYBULLET:-1}" = 1 ] && ! python -c "import pybullet" 2>/dev/null; then
    pip install --quiet --only-binary :all: pybullet==3.2.7 ||
        echo "pybullet: no wheel for this Python; the PyBullet checks are skipped"
fi

# openpi's WebSocket client (optional): its test against `robouniview serve` is skipped without
# it. Without its dependency pins (numpy < 2); it needs only websockets and msgpack here.
if [ "${ROBOUNIVIEW_TEST_OPENPI:-1}" = 1 ] && ! python -c "import openpi_client" 2>/dev/null; then
    pip install --quiet --no-deps openpi-client==0.1.2 ||
        echo "openpi-client: not installed; its server test is skipped"
fi

# The README's install command, with the venv's pinned maturin and the committed Cargo.lock.
export MATURIN_PEP517_ARGS="--locked"
pip install --quiet --no-build-isolation --force-reinstall --no-deps ./crates/robouniview-py

# The `robouniview` binary for the server tests (tests/test_server.py); built already under
# scripts/test.sh.
if [ -z "${ROBOUNIVIEW_BIN:-}" ]; then
    cargo build --release --locked -p robouniview-cli --bin robouniview
    export ROBOUNIVIEW_BIN="${CARGO_TARGET_DIR:-$PWD/target}/release/robouniview"
fi

# Vulkan loaders warn when this is unset; a private mode-700 folder silences it.
if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/robouniview-xdg-$(id -u)"
    mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi
# From the crate's folder, so that `import robouniview` is the installed wheel. Arguments go to
# pytest (`--durations=25`: where the time goes).
cd crates/robouniview-py
python -m pytest -q -rs tests "$@"
