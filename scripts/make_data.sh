#!/usr/bin/env bash
# make data: every env at every level into data/, D4RL sizes unless TRANSITIONS is set, on every
# core unless THREADS is set (the files are the same for any number), then a summary table
# (data/summary.md) of size, normalised return and generation time.
set -euo pipefail
cd "$(dirname "$0")/.."
CEDM=target/release/cedm
SEED=${SEED:-0}
mkdir -p data
summary=data/summary.jsonl
: > "$summary"
for env in hopper halfcheetah walker2d; do
    for level in random medium medium-replay expert medium-expert; do
        out=data/$env-$level.safetensors
        args=(--env "$env" --level "$level" --seed "$SEED" --cache data/ars --out "$out" --force)
        [ -n "${TRANSITIONS:-}" ] && args+=(--transitions "$TRANSITIONS")
        [ -n "${THREADS:-}" ] && args+=(--threads "$THREADS")
        start=$(date +%s.%N)
        "$CEDM" datagen "${args[@]}"
        end=$(date +%s.%N)
        "$CEDM" data info "$out" --json |
            .venv/bin/python -c "import json,sys; d=json.load(sys.stdin); d['seconds']=$end-$start; d.pop('feature'); print(json.dumps(d))" >> "$summary"
    done
done
.venv/bin/python scripts/datasets_table.py "$summary" > data/summary.md
cat data/summary.md
