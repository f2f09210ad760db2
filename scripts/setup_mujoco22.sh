#!/usr/bin/env bash
# MuJoCo 2.2.2 for the second physics backend (issue #18, docs/physics-versions.md): Debian's
# libmujoco2.2.2 (the library, opened at run time) and libmujoco-dev (the headers the build compiles
# sim/src/physics/mj22_fields.c against). Run by `make setup MUJOCO22=1`; idempotent.
set -euo pipefail
lib=/usr/lib/x86_64-linux-gnu/libmujoco.so.2.2.2
header=/usr/include/mujoco/mujoco.h
if [ -f "$lib" ] && [ -f "$header" ] && grep -q 'mjVERSION_HEADER 222' "$header"; then
    exit 0
fi
if [ -f "$header" ] && ! grep -q 'mjVERSION_HEADER 222' "$header"; then
    echo "setup: $header is not MuJoCo 2.2.2's; remove the package that put it there, or build with" >&2
    echo "       MUJOCO22_INCLUDE=<folder holding 2.2.2's mujoco/mujoco.h>" >&2
    exit 1
fi
if ! command -v apt-get >/dev/null; then
    echo "setup: MUJOCO22=1 installs Debian's libmujoco2.2.2 and libmujoco-dev with apt-get, which this" >&2
    echo "       machine lacks; install MuJoCo 2.2.2 by hand and set CEDM_MUJOCO22_LIB and MUJOCO22_INCLUDE" >&2
    exit 1
fi
sudo=""
[ "$(id -u)" = 0 ] || sudo=sudo
echo "setup: installing Debian's libmujoco2.2.2 and libmujoco-dev (MuJoCo 2.2.2)"
$sudo apt-get install -y -q libmujoco2.2.2 libmujoco-dev >/dev/null
