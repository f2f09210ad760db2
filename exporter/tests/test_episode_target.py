"""scripts/episode_target.py: one dataset episode as a `cedm eval --target FILE`, by rank or index."""

import subprocess
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "episode_target.py"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True, text=True)


def test_the_episode_of_a_rank_or_an_index_is_written_and_nothing_is_overwritten(tmp_path):
    # three episodes of 2, 3 and 1 steps, returns 2, 9 and 5
    rewards = np.array([1, 1, 3, 3, 3, 5], np.float32)
    obs = np.arange(12, dtype=np.float32).reshape(6, 2)
    ds = tmp_path / "d.safetensors"
    save_file(
        {
            "observations": obs,
            "rewards": rewards,
            "terminals": np.array([0, 1, 0, 0, 1, 0], np.float32),
            "timeouts": np.array([0, 0, 0, 0, 0, 1], np.float32),
        },
        str(ds),
    )
    out = tmp_path / "t.safetensors"
    r = run(ds, out, "--rank", 0)
    assert r.returncode == 0, r.stderr
    t = load_file(str(out))
    np.testing.assert_array_equal(t["observations"], obs[2:5])  # the best: return 9
    np.testing.assert_array_equal(t["rewards"], rewards[2:5])
    r = run(ds, out, "--index", 2)
    assert r.returncode != 0 and "add --force" in r.stderr
    r = run(ds, out, "--index", 2, "--force")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(load_file(str(out))["observations"], obs[5:6])
    r = run(ds, out, "--rank", 3, "--force")
    assert r.returncode != 0 and "0 to 2" in r.stderr
