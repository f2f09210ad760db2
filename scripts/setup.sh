#!/usr/bin/env bash
# Idempotent set-up of a fresh machine for `make test`, the exporter, training and the study: the
# Python venv (.venv, PyTorch included) with the exporter installed, and the MuJoCo 3.17.0 library
# from its mujoco==3.17.0 wheel in .mujoco-installed-by-make-setup/lib for mujoco-rs to link
# (scripts/setup_mujoco.sh; `make run` needs only that, and runs that alone).
# Quick when already done: a stamp records the requirements it was made from.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
stamp=.venv/.cedm-setup
want=$(cat exporter/requirements.txt exporter/pyproject.toml | sha256sum | cut -c1-16)

if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: creating .venv (PyTorch, safetensors, numpy, gymnasium, mujoco 3.17.0, the exporter)"
    [ -x .venv/bin/python ] || "$PY" -m venv .venv
    .venv/bin/python -m pip install -q --upgrade pip
    .venv/bin/python -m pip install -q -r exporter/requirements.txt
    .venv/bin/python -m pip install -q -e exporter
    echo "$want" > "$stamp"
fi

# the library from the wheel just installed (.venv's mujoco), one script for `make build` and this
exec scripts/setup_mujoco.sh --from-venv
