"""Every mistake on the exporter's command line ends in one `error:` line naming the problem and
the fix, exit status 2, no traceback and no file written."""

import json
import os
import subprocess
import sys

import pytest
from cedm_export import limits
from cedm_export.data import save_dataset, synthetic_dataset
from commands import export_args, exporter

run = exporter


def hopper_dataset(path, seed, n_episodes, ep_len, recorded_env):
    """A synthetic Hopper dataset whose metadata says it was made for `recorded_env`."""
    data = synthetic_dataset("hopper", seed=seed, n_episodes=n_episodes, ep_len=ep_len)
    cols = [data[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")]
    save_dataset(path, *cols, metadata={"dataset": json.dumps({"env": recorded_env})})
    return path


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    ds = hopper_dataset(d / "d.safetensors", 1, 4, 40, "hopper")
    code, err = run(
        "golden",
        "--arch",
        "dt",
        "--env",
        "hopper",
        "--out-dir",
        str(d / "g"),
        "--steps",
        "5",
        "--hidden",
        "16",
        "--layers",
        "1",
    )
    assert code == 0, err
    return d, ds, d / "g" / "dt_hopper.pt"


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--n-head", "0"], "--n-head 0"),
        (["--context-len", "0"], "--context-len 0"),
        (["--context-len", str(limits.K_MAX + 1)], f"--context-len {limits.K_MAX + 1}"),
        (["--n-bins", "0"], "--n-bins 0"),
        (["--target", "foo"], "--target 'foo'"),
        (["--return-scale", "0"], "--return-scale"),
    ],
)
def test_export_flags_out_of_range(files, extra, says):
    d, ds, ckpt = files
    out = d / "never.safetensors"
    arch = "cedt" if "--target" in extra else "dt"
    if arch == "cedt":
        ckpt_args = ["--checkpoint", str(ckpt)]  # a DT checkpoint: the target is checked first either way
        arch = "dt"
    else:
        ckpt_args = ["--checkpoint", str(ckpt)]
    code, err = run(
        "export", "--arch", arch, *ckpt_args, "--dataset", str(ds), "--env", "hopper", "--out", str(out), *extra
    )
    assert code == 2 and says in err and "Traceback" not in err, err
    assert not out.exists()


def test_export_refuses_a_dataset_of_another_env(files, tmp_path):
    _, _, ckpt = files
    ds = hopper_dataset(tmp_path / "w.safetensors", 2, 3, 30, "walker2d")
    code, err = run(*export_args("dt", str(ckpt), str(ds), str(tmp_path / "p.safetensors")))
    assert code == 2 and "made for walker2d" in err, err


def test_export_refuses_a_dataset_with_a_nan(files, tmp_path):
    """The new user's case: one NaN observation. Before, export wrote the policy and exited 0, and
    the runtime then refused it blaming the checkpoint."""
    _, _, ckpt = files
    data = synthetic_dataset("hopper", seed=1, n_episodes=4, ep_len=40)
    data["observations"][100, 3] = float("nan")
    ds = tmp_path / "nan.safetensors"
    save_dataset(ds, *(data[k] for k in ("observations", "actions", "rewards", "terminals", "timeouts")))
    out = tmp_path / "p.safetensors"
    code, err = run(*export_args("dt", str(ckpt), str(ds), str(out)))
    assert code == 2 and "Traceback" not in err, err
    assert f"error: dataset {ds}: 'observations' holds NaN at row 100 (column 3)" in err, err
    assert "fix or drop that episode" in err and "checkpoint" not in err, err
    assert not out.exists()


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only folders")
def test_export_refuses_a_read_only_out(files, tmp_path):
    _, ds, ckpt = files
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    code, err = run(*export_args("dt", str(ckpt), str(ds), str(ro / "p.safetensors")))
    assert code == 2 and "cannot write" in err, err


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--steps", "0"], "--steps 0"),
        (["--hidden", "0"], "--hidden 0"),
        (["--heads", "3"], "not divisible"),
    ],
)
def test_golden_flags_out_of_range(tmp_path, extra, says):
    code, err = run("golden", "--arch", "dt", "--out-dir", str(tmp_path), *extra)
    assert code == 2 and says in err and "Traceback" not in err, err


def test_golden_does_not_overwrite_without_force(files):
    d, _, _ = files
    before = (d / "g" / "dt_hopper.pt").stat().st_mtime_ns
    code, err = run("golden", "--arch", "dt", "--env", "hopper", "--out-dir", str(d / "g"), "--steps", "5")
    assert code == 2 and "--force" in err, err
    assert (d / "g" / "dt_hopper.pt").stat().st_mtime_ns == before


def test_a_missing_dataset_is_one_clean_line(tmp_path):
    code, err = run(
        "train",
        "--arch",
        "dt",
        "--dataset",
        str(tmp_path / "none.safetensors"),
        "--env",
        "hopper",
        "--out-dir",
        str(tmp_path / "r"),
    )
    assert code == 2 and err.startswith("error:") and "Traceback" not in err, err


def test_export_into_a_path_that_cannot_be_a_folder(files):
    d, ds, ckpt = files
    code, err = run(*export_args("dt", str(ckpt), str(ds), str(ds / "p.safetensors")))  # ds is a file
    assert code == 2 and err.startswith("error:") and "Traceback" not in err, err


def test_help_lists_every_subcommand_and_shows_defaults():
    r = subprocess.run([sys.executable, "-m", "cedm_export", "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    for cmd in ("export", "golden", "simref", "dataset", "train"):
        assert cmd in r.stdout, cmd
    for cmd, default in (("export", "(default: 20)"), ("golden", "(default: 240)"), ("train", "(default: 64)")):
        r = subprocess.run([sys.executable, "-m", "cedm_export", cmd, "--help"], capture_output=True, text=True)
        assert r.returncode == 0 and default in " ".join(r.stdout.split()), (cmd, r.stdout)


def test_golden_takes_out_as_export_does(tmp_path):
    code, err = run(
        "golden",
        "--arch",
        "dt",
        "--env",
        "hopper",
        "--out",
        str(tmp_path),
        "--steps",
        "5",
        "--hidden",
        "16",
        "--layers",
        "1",
    )
    assert code == 0, err
    assert (tmp_path / "dt_hopper.f32.policy.safetensors").exists()


def test_simref_does_not_overwrite_without_force(tmp_path):
    mine = tmp_path / "sim_hopper_model.safetensors"
    mine.write_bytes(b"the user's file")
    code, err = run("simref", "--out", str(tmp_path))
    assert code == 2 and "--force" in err and "Traceback" not in err, err
    assert mine.read_bytes() == b"the user's file"
