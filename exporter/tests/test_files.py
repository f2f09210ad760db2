"""Nothing lost: every exporter writer goes through cedm_export.files.atomic (issue 10)."""

import os
import stat
from pathlib import Path

import numpy as np
import pytest
from cedm_export.files import atomic, write_text


def test_a_whole_write_replaces_the_file(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    write_text(p, "new")
    assert p.read_text() == "new"
    assert sorted(tmp_path.iterdir()) == [p]


def test_an_interrupted_write_keeps_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "x.txt"
    p.write_text("old")
    with pytest.raises(KeyboardInterrupt):
        with atomic(p) as tmp:
            Path(tmp).write_text("half of the new")
            raise KeyboardInterrupt
    assert p.read_text() == "old"
    assert sorted(tmp_path.iterdir()) == [p]


def test_json_refuses_nan_and_infinity_by_field():
    """No JSON the exporter writes may hold NaN or Infinity (invalid JSON, unreadable by the runtime)."""
    from cedm_export.errors import CedmError
    from cedm_export.files import json_text

    assert json_text({"b": 1.5, "a": [1, "x"]}, sort_keys=True) == '{"a": [1, "x"], "b": 1.5}'
    for bad, field in (({"a": {"b": [1.0, float("inf")]}}, "'a.b.1' is inf"), ({"t": float("nan")}, "'t' is nan")):
        with pytest.raises(CedmError, match=field):
            json_text(bad, "policy config")


def test_a_written_file_gets_the_umask_mode_not_0600(tmp_path):
    from safetensors.numpy import save_file

    mask = os.umask(0o022)
    try:
        with atomic(tmp_path / "p.safetensors") as tmp:
            save_file({"x": np.zeros(2, np.float32)}, str(tmp))
            os.chmod(tmp, 0o600)  # as a writer may create it
        assert stat.S_IMODE(os.stat(tmp_path / "p.safetensors").st_mode) == 0o644
    finally:
        os.umask(mask)


@pytest.fixture
def full_disk(tmp_path):
    """A 2 MiB tmpfs filled but for a few KiB: a real full disk (root and mount(8) needed)."""
    import shutil
    import subprocess

    where = tmp_path / "small"
    where.mkdir()
    if os.geteuid() != 0 or not shutil.which("mount"):
        pytest.skip("a full-disk test mounts a small tmpfs: needs root and mount(8)")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=2m", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"could not mount a tmpfs here: {r.stderr.strip()}")
    try:
        fd = os.open(where / "filler", os.O_WRONLY | os.O_CREAT)
        try:
            while os.write(fd, b"\0" * 4096):
                pass
        except OSError:
            pass
        finally:
            os.close(fd)
        os.truncate(where / "filler", os.path.getsize(where / "filler") - 8192)
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)  # lazy: a writer's traceback may hold a file open


def test_a_full_disk_is_one_error_naming_the_path_and_the_space_left(full_disk, tmp_path):
    """torch.save and safetensors each fail in their own words on a full disk; both come out as
    one CedmError naming the file and the free space, and leave no partial or temporary file."""
    import torch
    from cedm_export.errors import CedmError
    from safetensors.torch import save_file

    big = {"w": torch.zeros(1 << 16)}  # 256 KiB: more than the disk has left
    for name, write in [("ckpt.pt", lambda p: torch.save(big, p)), ("p.safetensors", lambda p: save_file(big, str(p)))]:
        with pytest.raises(CedmError, match=rf"could not write .*{name}: its disk is full \(0\.\d MiB free there\)"):
            with atomic(full_disk / name) as tmp:
                write(tmp)
        assert sorted(p.name for p in full_disk.iterdir()) == ["filler"]
    # a failure that is not a full disk keeps its own exception
    with pytest.raises(ValueError, match="not a full disk"):
        with atomic(tmp_path / "never-written") as tmp:
            Path(tmp).write_text("half")
            raise ValueError("not a full disk")
    assert not list(tmp_path.glob("*never-written*"))


def test_train_on_a_full_disk_says_so_in_one_line(full_disk, tmp_path):
    from commands import exporter
    from test_train import dataset

    ds = dataset(tmp_path / "d.safetensors")
    code, err = exporter(
        "train", "--arch", "dt", "--dataset", ds, "--env", "hopper", "--out-dir", full_disk / "run",
        "--steps", "2", "--hidden", "16", "--layers", "1", "--warmup", "1",
    )  # fmt: skip
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and "its disk is full" in err and "Traceback" not in err, err
    assert not [p for p in (full_disk / "run").rglob("*") if p.name.endswith(".tmp")]
