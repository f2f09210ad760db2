#!/usr/bin/env bash
# The aarch64 cross toolchain (issue #30, README "On a Raspberry Pi or a Jetson"), for `make cross`
# and `make test-aarch64`. rustup's toolchain here holds only the x86_64 std and cannot download
# another target, so this uses Debian's second Rust, which ships an aarch64 std as a multiarch
# package: rustc-web and cargo-web (/usr/bin/rustc, /usr/bin/cargo), libstd-rust-web-dev:arm64,
# the aarch64 gcc and libc to link with, and qemu-user-static to run the tests. Then the aarch64
# MuJoCo 3.17.0 library, from the mujoco wheel for manylinux_2_28_aarch64, into
# .mujoco-aarch64/lib (git-ignored), where the aarch64 cedm links it.
# Idempotent: quick when all is there. Refuses, saying what to do, where apt-get is not.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
pkgs=(rustc-web cargo-web libstd-rust-web-dev:arm64 gcc-aarch64-linux-gnu libc6-dev-arm64-cross
    qemu-user-static)

have_toolchain() {
    [ -x /usr/bin/rustc ] && [ -x /usr/bin/cargo ] && [ -x /usr/bin/qemu-aarch64-static ] &&
        command -v aarch64-linux-gnu-gcc >/dev/null &&
        [ -d /usr/lib/rustlib/aarch64-unknown-linux-gnu/lib ]
}

if ! have_toolchain; then
    if ! command -v apt-get >/dev/null || ! command -v dpkg >/dev/null; then
        echo "setup_cross: the aarch64 toolchain comes from Debian's packages (${pkgs[*]})," >&2
        echo "             and this machine has no apt-get. Either build natively on the aarch64 board" >&2
        echo "             (README: 'On a Raspberry Pi or a Jetson'), or install a Rust with the" >&2
        echo "             aarch64-unknown-linux-gnu std, aarch64-linux-gnu-gcc and qemu-aarch64-static" >&2
        echo "             yourself and run make cross CROSS_CARGO=... CROSS_RUSTC=..." >&2
        exit 1
    fi
    sudo=""
    [ "$(id -u)" = 0 ] || sudo=sudo
    if ! dpkg --print-foreign-architectures | grep -qx arm64; then
        echo "setup_cross: dpkg --add-architecture arm64"
        $sudo dpkg --add-architecture arm64
    fi
    echo "setup_cross: apt-get install ${pkgs[*]}"
    $sudo apt-get update -q >/dev/null
    $sudo env DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${pkgs[@]}" >/dev/null
    if ! have_toolchain; then
        echo "setup_cross: the packages installed, but /usr/bin/rustc, /usr/bin/cargo, aarch64-linux-gnu-gcc," >&2
        echo "             qemu-aarch64-static or /usr/lib/rustlib/aarch64-unknown-linux-gnu is still missing;" >&2
        echo "             check that this is Debian 12 or newer (rustc-web is in bookworm's updates)" >&2
        exit 1
    fi
fi

# the aarch64 MuJoCo library, the same 3.17.0 the x86 build links (scripts/setup_mujoco.sh)
dir=.mujoco-aarch64/lib
lib=$dir/libmujoco.so.3.17.0
if [ ! -f "$lib" ]; then
    tmp=$(mktemp -d)
    trap 'rm -rf "$tmp"' EXIT
    pip=("$PY" -m pip)
    if [ -x .venv/bin/python ]; then
        pip=(.venv/bin/python -m pip)
    elif ! "$PY" -m pip --version >/dev/null 2>&1; then
        "$PY" -m venv "$tmp/venv"
        pip=("$tmp/venv/bin/python" -m pip)
    fi
    # manylinux_2_28: with manylinux2014 pip finds only mujoco <= 3.3.4 for aarch64
    echo "setup_cross: downloading the aarch64 mujoco==3.17.0 wheel (its libmujoco.so.3.17.0 only)"
    "${pip[@]}" download -q --no-deps --only-binary=:all: --no-cache-dir --disable-pip-version-check \
        --platform manylinux_2_28_aarch64 --python-version 3.11 -d "$tmp" mujoco==3.17.0
    wheel=$(ls "$tmp"/mujoco-3.17.0-*aarch64*.whl)
    mkdir -p "$dir"
    "$PY" - "$wheel" "$lib.tmp" <<'PY'
import shutil, sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z, z.open("mujoco/libmujoco.so.3.17.0") as src, open(sys.argv[2], "wb") as dst:
    shutil.copyfileobj(src, dst)
PY
    mv "$lib.tmp" "$lib"
    ln -sf libmujoco.so.3.17.0 "$dir/libmujoco.so"
    echo "setup_cross: $lib from $(basename "$wheel")"
fi
