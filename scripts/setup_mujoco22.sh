#!/usr/bin/env bash
# MuJoCo 2.2.2 for the second physics backend (issue #18, docs/physics-versions.md): Debian's
# libmujoco2.2.2 (the library, opened at run time) and libmujoco-dev (the headers the build compiles
# sim/src/physics/mj22_fields.c against). Idempotent.
#   scripts/setup_mujoco22.sh            install, or fail saying why (`make setup MUJOCO22=1`)
#   scripts/setup_mujoco22.sh --if-possible
#                                        install where this machine can (apt-get, and root or sudo);
#                                        elsewhere say why in one line and exit 0 (`make test`, so that
#                                        every machine that can runs the 2.2 tests)
# The reason it could not is also written to target/mujoco22-skipped, for make test's summary.
set -euo pipefail
cd "$(dirname "$0")/.."
lenient=0
[ "${1:-}" = --if-possible ] && lenient=1
lib=/usr/lib/x86_64-linux-gnu/libmujoco.so.2.2.2
header=/usr/include/mujoco/mujoco.h
mkdir -p target
rm -f target/mujoco22-skipped

cannot() {
    if [ "$lenient" = 1 ]; then
        echo "setup: MuJoCo 2.2.2 not installed, so its tests will be skipped: $1" >&2
        echo "$1" > target/mujoco22-skipped
        exit 0
    fi
    echo "setup: $1" >&2
    exit 1
}

if [ -f "$lib" ] && [ -f "$header" ] && grep -q 'mjVERSION_HEADER 222' "$header"; then
    exit 0
fi
if [ -f "$header" ] && ! grep -q 'mjVERSION_HEADER 222' "$header"; then
    cannot "$header is not MuJoCo 2.2.2's; remove the package that put it there, or build with MUJOCO22_INCLUDE=<folder holding 2.2.2's mujoco/mujoco.h>"
fi
[ "$(uname -m)" = x86_64 ] || cannot "Debian's libmujoco2.2.2 is installed here for x86_64 only, and this is $(uname -m)"
command -v apt-get >/dev/null || cannot "it is installed with apt-get (Debian's libmujoco2.2.2 and libmujoco-dev), which this machine lacks; install MuJoCo 2.2.2 by hand and set CEDM_MUJOCO22_LIB and MUJOCO22_INCLUDE"
sudo=""
if [ "$(id -u)" != 0 ]; then
    if command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
        sudo=sudo
    else
        cannot "installing Debian's libmujoco2.2.2 needs root (or sudo without a password); run make setup MUJOCO22=1 as root"
    fi
fi
# a fresh machine's package lists may not know the packages yet
if ! apt-cache policy libmujoco2.2.2 2>/dev/null | grep -q 'Candidate: 2\.2\.2'; then
    echo "setup: apt-get update (the package lists do not have libmujoco2.2.2 yet)"
    $sudo apt-get update -q >/dev/null || cannot "apt-get update failed (no package registry reachable?)"
fi
echo "setup: installing Debian's libmujoco2.2.2 and libmujoco-dev (MuJoCo 2.2.2)"
$sudo apt-get install -y -q libmujoco2.2.2 libmujoco-dev >/dev/null || cannot "apt-get install libmujoco2.2.2 libmujoco-dev failed"
