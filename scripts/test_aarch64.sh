#!/usr/bin/env bash
# The aarch64 build end to end under qemu (issue #30; run by `make test-aarch64-e2e` after its
# builds, with the variables the Makefile passes): the no_std staticlib's C driver; the C example
# (examples/c/replay.c) against the aarch64 libcedm.so and libcedm.a, compared with the aarch64
# `cedm replay` (bound 0) and the x86 one (REPLAY_BOUND); one closed-loop `cedm rollout` of a
# bundled policy under qemu, compared with the x86 build's (ROLLOUT_BOUND). qemu's timings mean
# nothing, so nothing here is timed.
#
#   scripts/test_aarch64.sh OUT QEMU_CPU X86_CEDM
#
# OUT: the aarch64 build folder holding cedm, libcedm.so, libcedm.a and libcedm_nostd_check.a;
# X86_CEDM: the x86 cedm (target/release/cedm).
set -euo pipefail
cd "$(dirname "$0")/.."
out=$1 cpu=$2 x86=$3
PY=${PY:-.venv/bin/python}
XCC=${XCC:-aarch64-linux-gnu-gcc}
# never with -L (hangs on threads); SIGKILL, as a hung qemu ignores SIGTERM
qemu="timeout -s KILL 1200 qemu-aarch64-static -cpu $cpu"
# What the x86 and aarch64 builds may differ by: their kernels sum in different orders (NEON 4
# lanes, AVX-512 16 or AVX2 8), and libmujoco is another compilation. Measured 2026-12-22 (x86:
# AMD EPYC with AVX2; aarch64 under qemu -cpu cortex-a76): the C example's actions 8.3e-7 from the
# x86 `cedm replay`, and the rollout's return 9.4e-7 (relative) from the x86 one in the same 547
# steps. The bounds are about 5x and 10x those: the rollout's is wider, as a closed loop feeds a
# difference back into the physics, and an AVX-512 host sums in yet another order (docs/aarch64.md).
REPLAY_BOUND=${REPLAY_BOUND:-4e-6}
ROLLOUT_BOUND=${ROLLOUT_BOUND:-1e-5}

echo "test-aarch64: the no_std staticlib's C driver (qemu -cpu $cpu)"
$XCC -O2 -o "$out/nostd-driver" nostd-check/driver.c "$out/libcedm_nostd_check.a"
$qemu "$out/nostd-driver"

echo "test-aarch64: examples/c/replay.c against the aarch64 libcedm.so and libcedm.a (qemu -cpu $cpu)"
cflags=(-std=c11 -O2 -Wall -Wextra -Werror -Icapi/include)
$XCC "${cflags[@]}" -o "$out/replay" examples/c/replay.c -L"$out" -lcedm -Wl,-rpath,'$ORIGIN'
$XCC "${cflags[@]}" -o "$out/replay-static" examples/c/replay.c "$out/libcedm.a" \
    -lgcc_s -lutil -lrt -lpthread -lm -ldl -lc
demo=(--policy zoo/dt-hopper-demo.f16.safetensors --trajectory zoo/hopper-demo.trajectory.safetensors)
$PY examples/c/compare_replay.py --cedm "$qemu $out/cedm" "${demo[@]}" --runner "$qemu" \
    "$out/replay" "$out/replay-static"
$PY examples/c/compare_replay.py --cedm "$x86" "${demo[@]}" --runner "$qemu" --bound "$REPLAY_BOUND" \
    "$out/replay"

echo "test-aarch64: one closed-loop rollout under qemu -cpu $cpu against the x86 build's"
policy=zoo/hopper-medium/cedt.safetensors
roll=(rollout --policy "$policy" --episodes 1 --seed 0 --json)
$qemu "$out/cedm" "${roll[@]}" > "$out/rollout.aarch64.json"
"$x86" "${roll[@]}" > "$out/rollout.x86.json"
$PY - "$out/rollout.aarch64.json" "$out/rollout.x86.json" "$ROLLOUT_BOUND" <<'PY'
import json, sys
a, x = (json.load(open(p)) for p in sys.argv[1:3])
bound = float(sys.argv[3])
ok = True
for ea, ex in zip(a["episodes"], x["episodes"], strict=True):
    d = abs(ea["return"] - ex["return"]) / max(1.0, abs(ex["return"]))
    same_len = ea["steps"] == ex["steps"]
    print(f"rollout seed {ea['seed']}: aarch64 return {ea['return']:.6f} in {ea['steps']} steps, "
          f"x86 {ex['return']:.6f} in {ex['steps']}: relative difference {d:.3g} (bound {bound:g})")
    ok &= same_len and d <= bound
sys.exit(0 if ok else 1)
PY
