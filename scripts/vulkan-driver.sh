#!/usr/bin/env bash
# Sourced by the scripts that run the runtime: installs the software Vulkan adapter (Mesa
# lavapipe) when no Vulkan driver is present (Debian/Ubuntu, as root), and sets XDG_RUNTIME_DIR,
# which Vulkan loaders warn about when it is unset. Without a Vulkan driver wgpu would fall back
# to the OpenGL software adapter, about 20x slower.

have_vulkan() {
    # grep reads all of ldconfig's output (no -q): an early exit would fail the pipe (pipefail).
    # Either ICD folder may be empty.
    ldconfig -p 2>/dev/null | grep 'libvulkan\.so\.1' >/dev/null &&
        { compgen -G '/usr/share/vulkan/icd.d/*.json' >/dev/null || compgen -G '/etc/vulkan/icd.d/*.json' >/dev/null; }
}

if ! have_vulkan; then
    echo "no Vulkan driver found: installing the software adapter (mesa-vulkan-drivers)" >&2
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -q
        apt-get install -y -q --no-install-recommends mesa-vulkan-drivers libvulkan1
    else
        echo "error: install a Vulkan driver (Debian/Ubuntu: sudo apt-get install mesa-vulkan-drivers libvulkan1)" >&2
        exit 1
    fi
fi

if [ -z "${XDG_RUNTIME_DIR:-}" ] || [ ! -d "${XDG_RUNTIME_DIR}" ]; then
    export XDG_RUNTIME_DIR="${TMPDIR:-/tmp}/robouniview-xdg-$(id -u)"
    mkdir -p -m 700 "$XDG_RUNTIME_DIR"
fi
