#!/usr/bin/env bash
# make zoo: train every bundled policy from `make data` outputs, export it (f16) into
# zoo/<env>-<dataset>/<kind>.safetensors, and copy the held-out targets beside it.
# Runs live in runs/ (checkpoint.pt, log.jsonl): an interrupted `make zoo` resumes where it stopped.
# STEPS (default 10000) sets the length; LANES=2 trains two policies at a time, one core each;
# CPU0 moves lane 0 to another core.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
STEPS=${STEPS:-10000}
LANES=${LANES:-2}
SEED=${SEED:-0}
CPU0=${CPU0:-0} # lane l runs on core (l + CPU0) mod nproc
# env dataset kind, in lanes: line i goes to lane i mod LANES
ZOO=(
  "hopper medium-replay dt" "hopper medium-replay cedt"
  "hopper medium dt" "hopper medium cedt"
  "hopper medium-replay dc" "hopper medium-replay cedc"
  "hopper medium-replay dmamba" "hopper medium-replay cedmamba"
)
[ -n "${ONLY:-}" ] && ZOO=("$ONLY")

train_one() {
    local env=$1 ds=$2 kind=$3 cpu=$4
    local data=data/$env-$ds.safetensors run=runs/$env-$ds/$kind out=zoo/$env-$ds/$kind.safetensors
    [ -f "$data" ] || { echo "zoo: $data is missing; run 'make data' (or cedm datagen --env $env --level $ds)" >&2; return 1; }
    local resume=()
    [ -f "$run/checkpoint.pt" ] && resume=(--resume)
    mkdir -p "zoo/$env-$ds"
    taskset -c "$cpu" $PY -m cedm_export train --arch "$kind" --dataset "$data" --env "$env" --out-dir "$run" \
        --steps "$STEPS" --seed "$SEED" --threads 1 --export "$run/policy.safetensors" --force "${resume[@]}"
    cp "$run/policy.safetensors" "$out.tmp" && mv "$out.tmp" "$out"
    cp "$run/heldout.safetensors" "zoo/$env-$ds/heldout.safetensors"
    cp "$run/summary.json" "zoo/$env-$ds/$kind.summary.json"
}

lane() {
    local l=$1 i=0
    for entry in "${ZOO[@]}"; do
        if [ $((i % LANES)) -eq "$l" ]; then
            # shellcheck disable=SC2086
            train_one $entry $(((l + CPU0) % $(nproc))) || exit 1
        fi
        i=$((i + 1))
    done
}

pids=()
for ((l = 0; l < LANES; l++)); do lane "$l" & pids+=($!); done
status=0
for p in "${pids[@]}"; do wait "$p" || status=1; done
exit $status
