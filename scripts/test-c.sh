#!/usr/bin/env bash
# Tests the C API (crates/robouniview-c) as a user gets it: checks the committed header against
# cbindgen, builds the library, installs it under a temporary prefix (scripts/install-c.sh), then
# builds the C and C++ test programs with CMake against the installed package (find_package
# only; never the build tree) and runs them on the committed tiny episode, and builds and runs
# the C program again under AddressSanitizer with LeakSanitizer. Also compiles a program with
# the pkg-config flags. Installs cmake (and the software Vulkan adapter) when missing.
#
#   bash scripts/test-c.sh          ($CARGO_TARGET_DIR is honoured; a temporary folder is removed)
set -euo pipefail
cd "$(dirname "$0")/.."
root="$(pwd)"
start=$SECONDS
step() { printf '\n== %s (%ds)\n' "$1" "$((SECONDS - start))"; }

# The Vulkan driver (when missing) and XDG_RUNTIME_DIR, as for every script that runs the runtime.
source scripts/vulkan-driver.sh
apt_install() {
    if [ "$(id -u)" -eq 0 ] && command -v apt-get >/dev/null; then
        export DEBIAN_FRONTEND=noninteractive
        apt-get update -q
        apt-get install -y -q --no-install-recommends "$@"
    else
        echo "error: install $* (Debian/Ubuntu: sudo apt-get install $*)" >&2
        exit 1
    fi
}
missing=()
command -v cmake >/dev/null || missing+=(cmake)
command -v pkg-config >/dev/null || missing+=(pkg-config)
command -v cc >/dev/null || missing+=(gcc)
command -v c++ >/dev/null || missing+=(g++)
if [ ${#missing[@]} -gt 0 ]; then
    echo "installing ${missing[*]}"
    apt_install "${missing[@]}"
fi

target_dir="${CARGO_TARGET_DIR:-$root/target}"
case "$target_dir" in /*) ;; *) target_dir="$root/$target_dir" ;; esac
work="$(mktemp -d "${TMPDIR:-/tmp}/robouniview-c-test.XXXXXX")"
trap 'rm -rf "$work"' EXIT
prefix="$work/prefix"
weights="$root/tests/fixtures/policy_tiny.safetensors"

step "header: include/robouniview.h is what cbindgen generates (crates/robouniview-c/header-gen)"
cargo test --locked --quiet --manifest-path crates/robouniview-c/header-gen/Cargo.toml --target-dir "$target_dir/header-gen"

step "build: librobouniview and the episode dumper"
# The workspace's build, as scripts/test.sh makes it (after it, nothing is left to compile): a
# build of this package alone would resolve the dependencies' features differently and compile
# the runtime again.
cargo build --release --locked --workspace

step "install under a temporary prefix"
bash scripts/install-c.sh --no-build --prefix "$prefix"
"$target_dir/release/robouniview-dump-episode" tests/fixtures/episode_tiny.safetensors "$work/episode.bin"

step "pkg-config: a C program built with pkg-config's flags"
cat >"$work/version.c" <<'EOF'
#include <stdio.h>
#include <string.h>
#include <robouniview.h>
int main(void) {
    char want[32];
    snprintf(want, sizeof want, "%d.%d.%d", RV_VERSION_MAJOR, RV_VERSION_MINOR, RV_VERSION_PATCH);
    printf("librobouniview %s (header %s)\n", rv_version(), want);
    return strcmp(rv_version(), want) != 0;
}
EOF
pc_flags="$(PKG_CONFIG_PATH="$prefix/lib/pkgconfig" pkg-config --cflags --libs robouniview)"
# shellcheck disable=SC2086
cc -std=c99 -Wall -Werror "$work/version.c" -o "$work/version" $pc_flags -Wl,-rpath,"$prefix/lib"
"$work/version"

step "CMake: the C and C++ programs against the installed package"
# find_package asks for this version (MAJOR.MINOR of the header), so the version file is checked.
abi="$(sed -n 's/^#define RV_VERSION_\(MAJOR\|MINOR\) \([0-9]*\)$/\2/p' crates/robouniview-c/include/robouniview.h | paste -sd.)"
cmake -S crates/robouniview-c/tests/cmake -B "$work/build" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Release \
    -DRV_EXPECT_VERSION="$abi" >"$work/cmake.log" ||
    { cat "$work/cmake.log"; exit 1; }
grep 'robouniview .* from' "$work/cmake.log"
cmake --build "$work/build" -j2 >"$work/build.log" || { cat "$work/build.log"; exit 1; }
# The programs load the installed library, not the one in the build tree.
ldd "$work/build/test_c_api" | grep -q "$prefix/lib/librobouniview.so" ||
    { echo "error: test_c_api does not load the installed library:" >&2; ldd "$work/build/test_c_api" >&2; exit 1; }

step "C program: the episode, hostile calls, two threads, batches"
"$work/build/test_c_api" "$weights" "$work/episode.bin"

step "C++ program: the episode through robouniview.hpp"
"$work/build/test_cpp_api" "$weights" "$work/episode.bin"

step "C program under AddressSanitizer and LeakSanitizer (--quick)"
cmake -S crates/robouniview-c/tests/cmake -B "$work/build-asan" -DCMAKE_PREFIX_PATH="$prefix" -DCMAKE_BUILD_TYPE=Debug \
    -DRV_EXPECT_VERSION="$abi" -DRV_SANITIZE=address >"$work/cmake-asan.log" || { cat "$work/cmake-asan.log"; exit 1; }
cmake --build "$work/build-asan" -j2 >"$work/build-asan.log" || { cat "$work/build-asan.log"; exit 1; }
# The Vulkan and EGL drivers and layers stay loaded (RV_TEST_PIN: the loaders would unload them
# with each instance, and LeakSanitizer would then report their globals' allocations in a module
# it cannot name), and leaks inside the driver stack (Mesa, LLVM, the loader) are suppressed,
# nothing of librobouniview (crates/robouniview-c/tests/lsan.supp says why).
# wgpu loads (and unloads) the Vulkan loader and, for its GL backend, libEGL with its vendor
# library and Mesa's DRI driver too.
drivers="$( (
    echo libvulkan.so.1
    echo libEGL.so.1
    ls /usr/lib/*/dri/swrast_dri.so /usr/lib*/dri/swrast_dri.so
    sed -n 's/.*"library_path" *: *"\([^"]*\)".*/\1/p' /usr/share/vulkan/icd.d/*.json /etc/vulkan/icd.d/*.json \
        /usr/share/vulkan/implicit_layer.d/*.json /etc/vulkan/implicit_layer.d/*.json /usr/share/glvnd/egl_vendor.d/*.json
) 2>/dev/null | paste -sd: || true)"
RV_TEST_PIN="$drivers" ASAN_OPTIONS="detect_leaks=1:abort_on_error=0:exitcode=23" \
    LSAN_OPTIONS="suppressions=$root/crates/robouniview-c/tests/lsan.supp:print_suppressions=0" \
    "$work/build-asan/test_c_api" "$weights" "$work/episode.bin" --quick

step "C API tests passed"
