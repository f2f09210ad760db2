#!/usr/bin/env bash
# make zoo: train every bundled policy from `make data` outputs, export it (f16) into
# zoo/<env>-<dataset>/<kind>.safetensors, with its held-out targets beside it
# (<kind>.heldout.safetensors: each policy's own, since two runs on different data hold out
# different episodes) and its training summary (<kind>.summary.json).
# Runs live in runs/ (checkpoint.pt, log.jsonl): an interrupted `make zoo` resumes where it stopped.
# A policy whose study trial (runs/study/<env>-<dataset>-<kind>-s<SEED>, `make study`) has
# finished at the same step count is taken from there, not trained again; its summary names the
# trial, whose result lines are study/results/<trial>.jsonl.
# Each entry has its step count (the full recipe's 100,000 where the study has made it, else
# 10,000); STEPS overrides them all; LANES=2 trains two policies at a time, one core each;
# CPU0 moves lane 0 to another core.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=.venv/bin/python
LANES=${LANES:-2}
SEED=${SEED:-0}
CPU0=${CPU0:-0} # lane l runs on core (l + CPU0) mod nproc
# env dataset kind steps, in lanes: line i goes to lane i mod LANES
ZOO=(
  "hopper medium-replay dt 100000" "hopper medium-replay cedt 100000"
  "hopper medium dt 10000" "hopper medium cedt 10000"
  "hopper medium-replay dc 10000" "hopper medium-replay cedc 10000"
  "hopper medium-replay dmamba 10000" "hopper medium-replay cedmamba 10000"
)
[ -n "${ONLY:-}" ] && ZOO=("$ONLY")

# the steps a finished run's summary.json records (empty when there is none)
run_steps() {
    [ -f "$1/summary.json" ] || return 0
    $PY -c 'import json, sys; print(json.load(open(sys.argv[1]))["steps"])' "$1/summary.json"
}

train_one() {
    local env=$1 ds=$2 kind=$3 steps=${STEPS:-$4} cpu=$5
    local data=data/$env-$ds.safetensors run=runs/$env-$ds/$kind dir=zoo/$env-$ds
    local trial=$env-$ds-$kind-s$SEED
    mkdir -p "$dir"
    if [ "$(run_steps "runs/study/$trial")" = "$steps" ]; then
        run=runs/study/$trial
        echo "zoo: $dir/$kind from the study's finished trial $trial ($steps steps)" >&2
        $PY -c 'import json, sys; s = json.load(open(sys.argv[1])); s["study_trial"] = sys.argv[2]
print(json.dumps(s, indent=1))' "$run/summary.json" "$trial" > "$dir/$kind.summary.json.tmp"
    else
        [ -f "$data" ] || { echo "zoo: $data is missing; run 'make data' (or cedm datagen --env $env --level $ds)" >&2; return 1; }
        local resume=()
        [ -f "$run/checkpoint.pt" ] && resume=(--resume)
        taskset -c "$cpu" $PY -m cedm_export train --arch "$kind" --dataset "$data" --env "$env" --out-dir "$run" \
            --steps "$steps" --seed "$SEED" --threads 1 --export "$run/policy.safetensors" --force "${resume[@]}"
        cp "$run/summary.json" "$dir/$kind.summary.json.tmp"
    fi
    # the three files of a policy go in together: each copied beside, then renamed
    cp "$run/policy.safetensors" "$dir/$kind.safetensors.tmp"
    cp "$run/heldout.safetensors" "$dir/$kind.heldout.safetensors.tmp"
    mv "$dir/$kind.heldout.safetensors.tmp" "$dir/$kind.heldout.safetensors"
    mv "$dir/$kind.summary.json.tmp" "$dir/$kind.summary.json"
    mv "$dir/$kind.safetensors.tmp" "$dir/$kind.safetensors"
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
