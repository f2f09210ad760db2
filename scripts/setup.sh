#!/usr/bin/env bash
# Idempotent set-up of a fresh machine: the Python venv (.venv) with the exporter installed, and
# the MuJoCo 3.17.0 library from the mujoco==3.17.0 wheel in .mujoco-installed-by-make-setup/lib for mujoco-rs to link.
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

lib=$(.venv/bin/python - <<'PY'
import pathlib, mujoco
assert mujoco.__version__ == "3.17.0", f"mujoco {mujoco.__version__} in .venv, need 3.17.0"
print(pathlib.Path(mujoco.__file__).parent / "libmujoco.so.3.17.0")
PY
)
if [ ! -f .mujoco-installed-by-make-setup/lib/libmujoco.so.3.17.0 ] || ! cmp -s "$lib" .mujoco-installed-by-make-setup/lib/libmujoco.so.3.17.0; then
    echo "setup: installing libmujoco.so.3.17.0 into .mujoco-installed-by-make-setup/lib"
    mkdir -p .mujoco-installed-by-make-setup/lib
    cp "$lib" .mujoco-installed-by-make-setup/lib/libmujoco.so.3.17.0
    ln -sf libmujoco.so.3.17.0 .mujoco-installed-by-make-setup/lib/libmujoco.so
fi
