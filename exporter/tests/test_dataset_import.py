"""D4RL and Minari import, on small files built here with h5py in each layout."""

import json

import h5py
import numpy as np
import pytest
from cedm_export.data import episodes
from cedm_export.dataset import import_dataset
from cedm_export.errors import CedmError
from safetensors import safe_open
from safetensors.numpy import load_file


def d4rl_file(path, with_timeouts=True, dims=(11, 3)):
    rng = np.random.default_rng(0)
    n = 25
    with h5py.File(path, "w") as f:
        f["observations"] = rng.normal(size=(n, dims[0])).astype(np.float32)
        f["next_observations"] = rng.normal(size=(n, dims[0])).astype(np.float32)
        f["actions"] = rng.uniform(-1, 1, (n, dims[1])).astype(np.float32)
        f["rewards"] = rng.normal(size=n).astype(np.float32)
        term = np.zeros(n, bool)
        term[9] = True
        f["terminals"] = term
        if with_timeouts:
            tout = np.zeros(n, bool)
            tout[19] = True
            f["timeouts"] = tout
        f["infos/qpos"] = rng.normal(size=(n, 6))
        f["infos/qvel"] = rng.normal(size=(n, 6))
    return n


def test_d4rl_import_keeps_keys_and_episode_ends(tmp_path):
    src = tmp_path / "hopper-medium-v2.hdf5"
    n = d4rl_file(src)
    out = tmp_path / "out.safetensors"
    import_dataset(out, d4rl=src, env="hopper")
    d = load_file(str(out))
    assert set(d) == {
        "observations",
        "next_observations",
        "actions",
        "rewards",
        "terminals",
        "timeouts",
        "infos/qpos",
        "infos/qvel",
    }
    assert d["observations"].shape == (n, 11) and d["terminals"].dtype == np.uint8
    with h5py.File(src) as f:
        np.testing.assert_array_equal(d["observations"], f["observations"][:])
        np.testing.assert_array_equal(d["infos/qpos"], f["infos/qpos"][:])
    assert episodes(d) == [(0, 10), (10, 20)]  # the 5 trailing steps are an incomplete episode
    with safe_open(str(out), "np") as f:
        assert json.loads(f.metadata()["dataset"])["env"] == "hopper"


def test_d4rl_without_timeouts_is_cut_every_1000_steps(tmp_path):
    src = tmp_path / "q.hdf5"
    with h5py.File(src, "w") as f:
        f["observations"] = np.zeros((2500, 11), np.float32)
        f["actions"] = np.zeros((2500, 3), np.float32)
        f["rewards"] = np.ones(2500, np.float32)
        f["terminals"] = np.zeros(2500, bool)
    out = tmp_path / "o.safetensors"
    import_dataset(out, d4rl=src)
    d = load_file(str(out))
    assert list(np.nonzero(d["timeouts"])[0]) == [999, 1999]


def test_minari_import_splits_observations_and_flags(tmp_path):
    root = tmp_path / "mujoco" / "hopper" / "medium-v0"
    (root / "data").mkdir(parents=True)
    rng = np.random.default_rng(1)
    lens = [7, 4]
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, T in enumerate(lens):
            g = f.create_group(f"episode_{i}")
            g["observations"] = rng.normal(size=(T + 1, 11))
            g["actions"] = rng.uniform(-1, 1, (T, 3))
            g["rewards"] = rng.normal(size=T)
            term = np.zeros(T, bool)
            trunc = np.zeros(T, bool)
            (term if i == 0 else trunc)[-1] = True
            g["terminations"], g["truncations"] = term, trunc
            g.create_group("infos")
    (root / "metadata.json").write_text(json.dumps({"dataset_id": "mujoco/hopper/medium-v0"}))
    out = tmp_path / "m.safetensors"
    import_dataset(out, minari=root)
    d = load_file(str(out))
    assert d["observations"].shape == (11, 11) and d["next_observations"].shape == (11, 11)
    assert list(d["terminals"]) == [0] * 6 + [1] + [0] * 4
    assert list(d["timeouts"]) == [0] * 10 + [1]
    with h5py.File(root / "data" / "main_data.hdf5") as f:
        np.testing.assert_allclose(d["next_observations"][:7], f["episode_0/observations"][1:], rtol=1e-6)
    assert episodes(d) == [(0, 7), (7, 11)]


def test_bad_inputs_are_refused(tmp_path):
    out = tmp_path / "o.safetensors"
    with pytest.raises(CedmError, match="exactly one"):
        import_dataset(out)
    (tmp_path / "x.hdf5").write_bytes(b"junk")
    with pytest.raises(CedmError, match="cannot open"):
        import_dataset(out, d4rl=tmp_path / "x.hdf5")
    with pytest.raises(CedmError, match="not a Minari"):
        import_dataset(out, minari=tmp_path)
    src = tmp_path / "ok.hdf5"
    d4rl_file(src)
    import_dataset(out, d4rl=src)
    with pytest.raises(CedmError, match="--force"):
        import_dataset(out, d4rl=src)


def test_an_env_whose_dims_differ_is_refused(tmp_path):
    """A Hopper file (11/3) labelled walker2d (17/6) used to be written with exit 0."""
    src = tmp_path / "hopper.hdf5"
    d4rl_file(src)
    out = tmp_path / "o.safetensors"
    with pytest.raises(CedmError) as e:
        import_dataset(out, d4rl=src, env="walker2d")
    msg = str(e.value)
    assert "observation/action dims 11/3 but --env walker2d has 17/6; pass --env hopper" in msg, msg
    assert not out.exists()
    wide = tmp_path / "wide.hdf5"
    d4rl_file(wide, dims=(17, 6))
    with pytest.raises(CedmError, match="pass --env halfcheetah or --env walker2d"):
        import_dataset(out, d4rl=wide, env="hopper")
    odd = tmp_path / "odd.hdf5"
    d4rl_file(odd, dims=(5, 2))
    with pytest.raises(CedmError, match="5/2 .* import it without --env"):
        import_dataset(out, d4rl=odd, env="hopper")
    assert not out.exists()
    import_dataset(out, d4rl=wide, env="walker2d")  # the right env, and no env, are taken
    import_dataset(out, d4rl=odd, overwrite=True)


def test_nan_or_inf_is_refused_by_key_and_row(tmp_path):
    src = tmp_path / "inf.hdf5"
    d4rl_file(src)
    with h5py.File(src, "r+") as f:
        r = f["rewards"][:]
        r[4] = np.inf
        f["rewards"][...] = r
    out = tmp_path / "o.safetensors"
    with pytest.raises(CedmError, match=r"'rewards' holds Inf at row 4, in episode 0; fix or drop that episode"):
        import_dataset(out, d4rl=src, env="hopper")
    assert not out.exists()


def minari_folder(root, env_spec):
    """A two-episode Hopper Minari folder whose metadata names `env_spec`."""
    (root / "data").mkdir(parents=True)
    rng = np.random.default_rng(2)
    with h5py.File(root / "data" / "main_data.hdf5", "w") as f:
        for i, T in enumerate([5, 3]):
            g = f.create_group(f"episode_{i}")
            g["observations"] = rng.normal(size=(T + 1, 11))
            g["actions"] = rng.uniform(-1, 1, (T, 3))
            g["rewards"] = rng.normal(size=T)
            g["terminations"], g["truncations"] = np.zeros(T, bool), np.ones(T, bool)
    (root / "metadata.json").write_text(json.dumps({"dataset_id": "mujoco/hopper/medium-v0", "env_spec": env_spec}))
    return root


@pytest.mark.parametrize(
    "spec",
    [json.dumps({"id": "Hopper-v4", "entry_point": "gymnasium.envs.mujoco.hopper_v4:HopperEnv"}), {"id": "Hopper-v5"}],
)
def test_minari_takes_the_env_from_its_metadata(tmp_path, spec):
    root = minari_folder(tmp_path / "d", spec)
    out = tmp_path / "m.safetensors"
    _, meta = import_dataset(out, minari=root)
    with safe_open(str(out), "np") as f:
        assert json.loads(f.metadata()["dataset"])["env"] == "hopper"
    assert meta["env_id"] in ("Hopper-v4", "Hopper-v5")
    # the same env said again is fine; another is refused, naming both and the fix
    import_dataset(out, minari=root, env="hopper", overwrite=True)
    refused = r"names the env Hopper-v\d \(hopper\), but --env walker2d was given: drop --env"
    with pytest.raises(CedmError, match=refused):
        import_dataset(out, minari=root, env="walker2d", overwrite=True)


def test_minari_of_an_env_not_known_here_is_refused(tmp_path):
    root = minari_folder(tmp_path / "d", json.dumps({"id": "Ant-v4"}))
    with pytest.raises(CedmError, match="names the env Ant-v4, which is none of the envs known here"):
        import_dataset(tmp_path / "m.safetensors", minari=root)
