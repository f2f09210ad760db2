#!/usr/bin/env bash
# The MuJoCo 3.17.0 library alone, for the Rust build (`make build`, `make run`): libmujoco.so.3.17.0
# from the mujoco==3.17.0 wheel into .mujoco-installed-by-make-setup/lib, where mujoco-rs links it.
# Taken from .venv's mujoco when scripts/setup.sh has made one; otherwise the wheel alone is
# downloaded (pip download --no-deps: about 74 MB, no PyTorch), unpacked into a temporary folder
# and deleted. Quick when already done.
set -euo pipefail
cd "$(dirname "$0")/.."

PY=${PYTHON:-python3}
dir=.mujoco-installed-by-make-setup/lib
lib=$dir/libmujoco.so.3.17.0

install() {
    echo "setup: installing libmujoco.so.3.17.0 into $dir (from $2)"
    mkdir -p "$dir"
    cp "$1" "$lib.tmp"
    mv "$lib.tmp" "$lib"
    ln -sf libmujoco.so.3.17.0 "$dir/libmujoco.so"
}

venv_lib() {
    .venv/bin/python - <<'PY'
import pathlib, mujoco
assert mujoco.__version__ == "3.17.0", f"mujoco {mujoco.__version__} in .venv, need 3.17.0"
print(pathlib.Path(mujoco.__file__).parent / "libmujoco.so.3.17.0")
PY
}

# .venv's wheel where there is one (always from scripts/setup.sh, which passes --from-venv): the
# library the exporter and Gymnasium run on, so the two always agree
if [ "${1:-}" = --from-venv ] || { [ -x .venv/bin/python ] && venv_lib > /dev/null 2>&1; }; then
    from=$(venv_lib)
    if [ ! -f "$lib" ] || ! cmp -s "$from" "$lib"; then
        install "$from" ".venv's mujoco 3.17.0"
    fi
    exit 0
fi
[ -f "$lib" ] && exit 0

tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
# pip from $PY, or from a throwaway venv where $PY has none (Debian's python3 without python3-pip);
# --no-cache-dir: nothing left outside the repository
pip=("$PY" -m pip)
if ! "$PY" -m pip --version > /dev/null 2>&1; then
    "$PY" -m venv "$tmp/venv"
    pip=("$tmp/venv/bin/python" -m pip)
fi
echo "setup: downloading the mujoco==3.17.0 wheel alone (no PyTorch: that is make test's .venv)"
"${pip[@]}" download -q --no-deps --only-binary=:all: --no-cache-dir --disable-pip-version-check \
    -d "$tmp" mujoco==3.17.0
wheel=$(ls "$tmp"/mujoco-3.17.0-*.whl)
"$PY" - "$wheel" "$tmp/libmujoco.so.3.17.0" <<'PY'
import shutil, sys, zipfile
with zipfile.ZipFile(sys.argv[1]) as z, z.open("mujoco/libmujoco.so.3.17.0") as src, open(sys.argv[2], "wb") as dst:
    shutil.copyfileobj(src, dst)
PY
install "$tmp/libmujoco.so.3.17.0" "$(basename "$wheel")"
