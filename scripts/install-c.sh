#!/usr/bin/env bash
# Installs the C library of robouniview (crates/robouniview-c) under a prefix, as `cargo cinstall`
# does, plus a CMake package:
#
#   PREFIX/LIBDIR/librobouniview.so.X.Y.Z (+ .so.ABI and .so links; .dylib on macOS)
#   PREFIX/LIBDIR/librobouniview.a                      (unless --no-static)
#   PREFIX/INCLUDEDIR/robouniview/robouniview.h, robouniview.hpp
#   PREFIX/LIBDIR/pkgconfig/robouniview.pc
#   PREFIX/LIBDIR/cmake/robouniview/robouniviewConfig.cmake, robouniviewConfigVersion.cmake
#
# Usage: scripts/install-c.sh [--prefix DIR] [--libdir DIR] [--includedir DIR] [--destdir DIR]
#                             [--no-build] [--no-static] [--strip]
#   --prefix      where to install (default /usr/local)
#   --libdir      libraries, relative to the prefix (default lib; e.g. lib/x86_64-linux-gnu)
#   --includedir  headers, relative to the prefix (default include)
#   --destdir     stage under DIR (packaging; the files still name PREFIX); DESTDIR works too
#   --no-build    install what `cargo build --release -p robouniview-c` built last
#   --no-static   leave out the static library
#   --strip       strip debug information from the installed libraries
# The build is `cargo build --release --locked -p robouniview-c` in $CARGO_TARGET_DIR (default
# target/).
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
crate="$root/crates/robouniview-c"

prefix=/usr/local
libdir=lib
includedir=include
destdir="${DESTDIR:-}"
build=1
static=1
strip_debug=0
while [ $# -gt 0 ]; do
    case "$1" in
    --prefix) prefix="$2"; shift 2 ;;
    --prefix=*) prefix="${1#*=}"; shift ;;
    --libdir) libdir="$2"; shift 2 ;;
    --libdir=*) libdir="${1#*=}"; shift ;;
    --includedir) includedir="$2"; shift 2 ;;
    --includedir=*) includedir="${1#*=}"; shift ;;
    --destdir) destdir="$2"; shift 2 ;;
    --destdir=*) destdir="${1#*=}"; shift ;;
    --no-build) build=0; shift ;;
    --no-static) static=0; shift ;;
    --strip) strip_debug=1; shift ;;
    -h | --help) sed -n '2,22p' "$0"; exit 0 ;;
    *) echo "install-c.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done
case "$libdir$includedir" in
/*) echo "install-c.sh: --libdir and --includedir are relative to the prefix" >&2; exit 2 ;;
esac
prefix="${prefix%/}"
case "$prefix" in
/*) ;;
*) prefix="$(pwd)/$prefix" ;;
esac

# The version is the header's (which a compile-time check ties to the crate's).
header="$crate/include/robouniview.h"
version_part() { sed -n "s/^#define RV_VERSION_$1 \([0-9]*\)$/\1/p" "$header"; }
major="$(version_part MAJOR)"
minor="$(version_part MINOR)"
patch="$(version_part PATCH)"
if [ -z "$major" ] || [ -z "$minor" ] || [ -z "$patch" ]; then
    echo "install-c.sh: no RV_VERSION_* in $header" >&2
    exit 1
fi
version="$major.$minor.$patch"
# The ABI version in the SONAME (crates/robouniview-c/build.rs): 0.y before 1.0, else the major.
if [ "$major" = 0 ]; then abi="0.$minor"; else abi="$major"; fi

target_dir="${CARGO_TARGET_DIR:-$root/target}"
case "$target_dir" in
/*) ;;
*) target_dir="$root/$target_dir" ;;
esac
if [ "$build" = 1 ]; then
    (cd "$root" && cargo build --release --locked -p robouniview-c)
fi
out="$target_dir/release"

case "$(uname -s)" in
Darwin)
    built_shared="$out/librobouniview_c.dylib"
    shared_file="librobouniview.$version.dylib"
    soname="librobouniview.$abi.dylib"
    dev_link="librobouniview.dylib"
    static_deps="-lSystem -lc -lm"
    ;;
*)
    built_shared="$out/librobouniview_c.so"
    shared_file="librobouniview.so.$version"
    soname="librobouniview.so.$abi"
    dev_link="librobouniview.so"
    # rustc --print native-static-libs for the staticlib (Linux, glibc).
    static_deps="-ldl -lgcc_s -lutil -lrt -lpthread -lm -lc"
    ;;
esac
built_static="$out/librobouniview_c.a"
for f in "$built_shared" $([ "$static" = 1 ] && echo "$built_static"); do
    if [ ! -f "$f" ]; then
        echo "install-c.sh: $f is missing: run without --no-build (or cargo build --release -p robouniview-c)" >&2
        exit 1
    fi
done

lib="$destdir$prefix/$libdir"
inc="$destdir$prefix/$includedir/robouniview"
mkdir -p "$lib/pkgconfig" "$lib/cmake/robouniview" "$inc"
install -m 755 "$built_shared" "$lib/$shared_file"
ln -sf "$shared_file" "$lib/$soname"
ln -sf "$soname" "$lib/$dev_link"
if [ "$static" = 1 ]; then
    install -m 644 "$built_static" "$lib/librobouniview.a"
fi
if [ "$strip_debug" = 1 ] && command -v strip >/dev/null; then
    strip --strip-debug "$lib/$shared_file" $([ "$static" = 1 ] && echo "$lib/librobouniview.a")
fi
install -m 644 "$crate/include/robouniview.h" "$crate/include/robouniview.hpp" "$inc/"

# From PREFIX/LIBDIR/cmake/robouniview back to PREFIX.
up="../.."
rest="$libdir"
while [ -n "$rest" ] && [ "$rest" != . ]; do
    up="$up/.."
    case "$rest" in */*) rest="${rest#*/}" ;; *) rest="" ;; esac
done
pointer_bytes="$(( $(getconf LONG_BIT 2>/dev/null || echo 64) / 8 ))"
static_cmake="$(echo "$static_deps" | sed 's/-l//g; s/ /;/g')"
fill() {
    sed -e "s|@PREFIX@|$prefix|g" -e "s|@LIBDIR@|$libdir|g" -e "s|@INCLUDEDIR@|$includedir|g" \
        -e "s|@VERSION@|$version|g" -e "s|@VERSION_MAJOR@|$major|g" -e "s|@VERSION_MINOR@|$minor|g" \
        -e "s|@PREFIX_FROM_CONFIG@|$up|g" -e "s|@SHARED_FILE@|$shared_file|g" -e "s|@SONAME@|$soname|g" \
        -e "s|@STATIC_FILE@|librobouniview.a|g" -e "s|@STATIC_DEPS_CMAKE@|$static_cmake|g" \
        -e "s|@STATIC_DEPS_PC@|$static_deps|g" -e "s|@SIZEOF_VOID_P@|$pointer_bytes|g" "$1" >"$2"
}
fill "$crate/cmake/robouniview.pc.in" "$lib/pkgconfig/robouniview.pc"
fill "$crate/cmake/robouniviewConfig.cmake.in" "$lib/cmake/robouniview/robouniviewConfig.cmake"
fill "$crate/cmake/robouniviewConfigVersion.cmake.in" "$lib/cmake/robouniview/robouniviewConfigVersion.cmake"
echo "installed librobouniview $version under $destdir$prefix ($libdir/$shared_file, $includedir/robouniview/, pkg-config and CMake files)"
