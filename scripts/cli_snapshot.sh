#!/usr/bin/env bash
# The outputs of ~60 `cedm` invocations (every command's --help, the bundled zoo policies on a
# few episodes with fixed seeds, datasets, and the refusals of bad input) into OUT, one file per
# invocation with its exit status, stdout and stderr, so that a redesign can be held to "the
# same outputs" with `diff -r BEFORE AFTER`. Figures that change from run to run (latencies,
# jitter, RSS) are masked; everything else is kept as printed.
#
# usage: scripts/cli_snapshot.sh OUT [CEDM]     (CEDM: target/release/cedm)
# Inputs are made once into target/cli-inputs: a 20000-transition hopper-medium dataset
# (cedm datagen) and small broken or relabelled copies (with .venv's python).
set -euo pipefail
OUT=${1:?usage: scripts/cli_snapshot.sh OUT [CEDM]}
BIN=${2:-target/release/cedm}
IN=target/cli-inputs
PY=.venv/bin/python
mkdir -p "$OUT" "$IN"
BIN=$(realpath "$BIN")

if [ ! -f "$IN/ds.safetensors" ]; then
    "$BIN" datagen --env hopper --level medium --transitions 20000 --threads 1 \
        --out "$IN/ds.safetensors" >/dev/null
fi
if [ ! -f "$IN/.fixtures" ]; then
    "$PY" scripts/episode_target.py zoo/hopper-medium/cedt.heldout.safetensors \
        "$IN/target.safetensors" --index 2 --force >/dev/null
    "$PY" - "$IN" <<'EOF'
import json, sys
import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file, save_file
d = sys.argv[1]
src = f"{d}/ds.safetensors"
a = load_file(src)
with safe_open(src, "np") as f:
    meta = f.metadata()
cut = {k: v[:3000] for k, v in a.items()}
cut["timeouts"][-1] = 1
save_file({k: v for k, v in cut.items() if k != "timeouts"}, f"{d}/no-timeouts.safetensors", meta)
short = dict(cut, rewards=cut["rewards"][:2999])
save_file(short, f"{d}/short-rewards.safetensors", meta)
m = json.loads(meta["dataset"]); m["env"] = "walker2d"
save_file(cut, f"{d}/says-walker.safetensors", {"dataset": json.dumps(m)})
save_file(cut, f"{d}/no-meta.safetensors")
nan = {k: v.copy() for k, v in cut.items()}
nan["observations"][7, 2] = np.nan
save_file(nan, f"{d}/nan-obs.safetensors", meta)
none = dict(cut, terminals=np.zeros(3000, np.uint8), timeouts=np.zeros(3000, np.uint8))
save_file(none, f"{d}/no-episode.safetensors", meta)
EOF
    touch "$IN/.fixtures"
fi

# mask what differs between two runs of the same command: timings and memory, and OUT itself
normalise() {
    OUT="$OUT" "$PY" -c '
import json, os, re, sys
text = sys.stdin.read().replace(os.environ["OUT"], "OUT")
VOLATILE = {"step_latency", "jitter", "rss_kib", "peak_rss_kib", "p50_us", "p99_us",
            "p999_us", "max_us", "mean_us", "allocations_per_step", "steps_per_second",
            "seconds", "wall_s"}
def scrub(v):
    if isinstance(v, dict):
        return {k: ("#" if k in VOLATILE else scrub(x)) for k, x in v.items()}
    if isinstance(v, list):
        return [scrub(x) for x in v]
    return v
try:
    print(json.dumps(scrub(json.loads(text)), indent=1, sort_keys=False))
except ValueError:
    text = re.sub(r"[0-9.]+ (us|ms|KiB|steps/s)", r"# \1", text)
    text = re.sub(r"(RSS|peak) [0-9]+", r"\1 #", text)
    sys.stdout.write(text)
'
}

n=0
case_() {
    local name=$1
    shift
    n=$((n + 1))
    local rc=0
    "$BIN" "$@" >"$OUT/$name.stdout.raw" 2>"$OUT/$name.stderr.raw" || rc=$?
    {
        echo "\$ cedm $*"
        echo "exit $rc"
        echo "--- stdout"
        normalise <"$OUT/$name.stdout.raw"
        echo "--- stderr"
        normalise <"$OUT/$name.stderr.raw"
    } >"$OUT/$name.txt"
    rm -f "$OUT/$name.stdout.raw" "$OUT/$name.stderr.raw"
}

Z=zoo/hopper-medium
R=zoo/hopper-medium-replay
DEMO=zoo/dt-hopper-demo.f16.safetensors
DS=$IN/ds.safetensors

case_ help --help
for c in inspect sim rollout eval eace metrics datagen bench bench-sim mujoco-diff replay run serve; do
    case_ "help-$c" "$c" --help
done
case_ help-data-info data info --help

case_ inspect-dt inspect $Z/dt.safetensors
case_ inspect-cedmamba-json inspect --json $R/cedmamba.safetensors
case_ inspect-demo inspect $DEMO
case_ inspect-dataset inspect $DS

case_ rollout-dt-json rollout --policy $Z/dt.safetensors --episodes 2 --seed 3 --json
case_ rollout-cedc rollout --policy $R/cedc.safetensors --episodes 2 --seed 1
case_ rollout-demo rollout --policy $DEMO --episodes 1
case_ rollout-episodes-0 rollout --policy $Z/dt.safetensors --episodes 0
case_ rollout-walker rollout --policy $Z/dt.safetensors --env walker2d
case_ rollout-dataset-as-policy rollout --policy $DS

case_ eval-cedt-json eval --policy $Z/cedt.safetensors --episodes 2 --seed 1 --threads 2 --json
case_ eval-dt eval --policy $Z/dt.safetensors --episodes 2 --seed 5 --threads 1
case_ eval-heldout3 eval --policy $Z/dt.safetensors --episodes 1 --target heldout:3 --threads 1 --json
case_ eval-velocity eval --policy $Z/cedt.safetensors --episodes 1 --target velocity:2.0:0.3 --threads 1 --json
case_ eval-file-cedt eval --policy $Z/cedt.safetensors --episodes 1 --target $IN/target.safetensors --threads 1 --json
case_ eval-file-dt eval --policy $Z/dt.safetensors --episodes 1 --target $IN/target.safetensors --threads 1
case_ eval-eace eval --policy $R/cedmamba.safetensors --episodes 1 --threads 1 --eace-dataset $R/cedmamba.heldout.safetensors
case_ eval-plot eval --policy $R/dc.safetensors --episodes 2 --threads 2 --plot "$OUT/eval-plot.svg" --force --json
case_ eval-demo eval --policy $DEMO --episodes 1
case_ eval-episodes-0 eval --policy $Z/dt.safetensors --episodes 0
case_ eval-episodes-big eval --policy $Z/dt.safetensors --episodes 100001
case_ eval-threads-0 eval --policy $Z/dt.safetensors --episodes 1 --threads 0
case_ eval-heldout12 eval --policy $Z/dt.safetensors --episodes 1 --target heldout:12
case_ eval-velocity-out eval --policy $Z/cedt.safetensors --episodes 1 --target velocity:50
case_ eval-velocity-dt eval --policy $Z/dt.safetensors --episodes 1 --target velocity:1.0
case_ eval-file-many eval --policy $Z/cedt.safetensors --episodes 1 --target $Z/cedt.heldout.safetensors
case_ eval-file-nan eval --policy $Z/cedt.safetensors --episodes 1 --target $IN/nan-obs.safetensors
case_ eval-eace-walker eval --policy $Z/dt.safetensors --episodes 1 --eace-dataset $IN/says-walker.safetensors
case_ eval-eace-ds eval --policy $Z/dt.safetensors --episodes 1 --eace-dataset $DS
case_ eval-plot-png eval --policy $Z/dt.safetensors --episodes 1 --plot "$OUT/x.png"

case_ eace-cedt-json eace --policy $Z/cedt.safetensors --dataset $Z/cedt.heldout.safetensors --json
case_ eace-dmamba eace --policy $R/dmamba.safetensors --dataset $R/dmamba.heldout.safetensors
case_ eace-all eace --policy $Z/dt.safetensors --dataset $IN/no-meta.safetensors --episodes all --json
case_ eace-ds-heldout eace --policy $Z/dt.safetensors --dataset $DS
case_ eace-other-run eace --policy $Z/dt.safetensors --dataset $R/dt.heldout.safetensors
case_ eace-walker eace --policy $Z/dt.safetensors --dataset $IN/says-walker.safetensors --episodes all
case_ eace-walker-forced eace --policy $Z/dt.safetensors --dataset $IN/says-walker.safetensors --episodes all --force-env
case_ eace-no-timeouts eace --policy $Z/dt.safetensors --dataset $IN/no-timeouts.safetensors --episodes all
case_ eace-short eace --policy $Z/dt.safetensors --dataset $IN/short-rewards.safetensors --episodes all
case_ eace-nan eace --policy $Z/dt.safetensors --dataset $IN/nan-obs.safetensors --episodes all
case_ eace-no-episode eace --policy $Z/dt.safetensors --dataset $IN/no-episode.safetensors --episodes all
case_ eace-demo eace --policy $DEMO --dataset $Z/dt.heldout.safetensors --episodes all
case_ eace-policy-as-dataset eace --policy $Z/dt.safetensors --dataset $Z/cedt.safetensors --episodes all

case_ data-info data info $DS
case_ data-info-json data info --json $DS
case_ data-info-feature data info --feature-index 3 $Z/dt.heldout.safetensors
case_ data-info-feature-out data info --feature-index 11 $DS
case_ data-info-policy data info $Z/dt.safetensors
case_ data-info-walker data info --env walker2d $DS
case_ data-info-walker-label data info $IN/says-walker.safetensors
case_ data-info-no-meta data info $IN/no-meta.safetensors
case_ data-info-no-meta-env data info --env hopper $IN/no-meta.safetensors
case_ data-info-no-timeouts data info $IN/no-timeouts.safetensors
case_ data-info-short data info $IN/short-rewards.safetensors
case_ data-info-nan data info $IN/nan-obs.safetensors
case_ data-info-no-episode data info $IN/no-episode.safetensors

case_ sim-dataset-json sim --dataset $DS --row 5 --json
case_ sim-dataset sim --dataset $Z/dt.heldout.safetensors --row 0
case_ sim-dataset-actions sim --dataset $DS --row 0 --actions $Z/dt.heldout.safetensors
case_ sim-row-out sim --dataset $DS --row 99999999
case_ sim-walker sim --dataset $DS --env walker2d
case_ sim-walker-label sim --dataset $IN/says-walker.safetensors
case_ sim-no-meta sim --dataset $IN/no-meta.safetensors
case_ sim-no-timeouts sim --dataset $IN/no-timeouts.safetensors
case_ sim-short sim --dataset $IN/short-rewards.safetensors
case_ sim-nan sim --dataset $IN/nan-obs.safetensors
case_ sim-policy sim --dataset $Z/dt.safetensors

case_ replay-demo-json replay --policy $DEMO --trajectory zoo/hopper-demo.trajectory.safetensors --json
case_ replay-cedt replay --policy $Z/cedt.safetensors --trajectory $IN/target.safetensors
case_ replay-many replay --policy $Z/dt.safetensors --trajectory $Z/dt.heldout.safetensors

# a budget no step overruns on a loaded machine: an over-budget fault would change the returns
NOLATE="--budget-us 10000000"
case_ run-cedt-json run --policy $Z/cedt.safetensors --episodes 2 --seed 4 $NOLATE --json
case_ run-dmamba run --policy $R/dmamba.safetensors --episodes 1 --seed 2 $NOLATE
case_ run-faults-json run --policy $Z/dt.safetensors --episodes 1 --inject-nan-every 7 --safe-action zero --max-faults 3 $NOLATE --json
case_ run-demo run --policy $DEMO --episodes 1 $NOLATE
case_ run-hz run --policy $Z/dt.safetensors --hz 50
case_ run-episodes-0 run --policy $Z/dt.safetensors --episodes 0

case_ bench-json bench --policy $DEMO --steps 100 --warmup 10 --json
case_ datagen-exists datagen --env hopper --level medium --transitions 2000 --out $DS

sed -i "s|$OUT|OUT|g" "$OUT"/*.txt
echo "$n invocations into $OUT"
