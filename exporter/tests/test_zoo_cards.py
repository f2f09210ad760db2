"""zoo/cards.json: each card's commands are complete, and are what scripts/zoo_cards.py builds."""

import json
import os
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import zoo_cards  # noqa: E402

CARDS = json.loads((ROOT / "zoo" / "cards.json").read_text())


def cedm_or_skip():
    cedm = os.environ.get("CEDM_BIN") or str(ROOT / "target" / "release" / "cedm")
    if not Path(cedm).exists():
        pytest.skip("no cedm binary (set CEDM_BIN or build target/release/cedm)")
    return cedm


def test_the_card_command_is_the_one_run_without_json(tmp_path):
    """run_eval used to cut the last argument, not --json: the EACE dataset's path went."""
    fake = tmp_path / "cedm"
    fake.write_text('#!/bin/sh\necho "$@" > "$(dirname "$0")/args"; echo "{}"\n')
    fake.chmod(0o755)
    pol = zoo_cards.ZOO / "hopper-medium" / "dt.safetensors"
    heldout = zoo_cards.heldout_path(pol)
    result, command = zoo_cards.run_eval(str(fake), pol, episodes=20, seed=0, eace=heldout)
    assert result == {}
    ran = (tmp_path / "args").read_text().split()
    assert ran[-1] == "--json" and "cedm " + " ".join(ran[:-1]) == command
    assert command == (
        "cedm eval --policy zoo/hopper-medium/dt.safetensors --episodes 20 --seed 0 "
        "--eace-dataset zoo/hopper-medium/dt.heldout.safetensors"
    )


@pytest.mark.parametrize("key", sorted(CARDS))
def test_each_card_eval_command_is_what_the_script_builds(key):
    c = CARDS[key]
    pol = ROOT / c["policy"]
    want = zoo_cards.eval_args(pol, **zoo_cards.FULL, eace=zoo_cards.heldout_path(pol))
    assert c["eval"]["command"] == " ".join(["cedm", *want])
    assert c["heldout"] == str(zoo_cards.heldout_path(pol).relative_to(ROOT))
    assert c["check"]["command"] == " ".join(["cedm", *zoo_cards.eval_args(pol, **zoo_cards.CHECK)])
    for which in ("eval", "check"):
        args = shlex.split(c[which]["command"])
        assert not args[-1].startswith("--"), (key, which, c[which]["command"])  # no flag left without its value
        for i, a in enumerate(args):
            if a in ("--policy", "--eace-dataset"):
                assert (ROOT / args[i + 1]).is_file(), (key, a, args[i + 1])


def test_a_card_eval_command_runs_and_gives_its_eace():
    """The card's command as printed (one episode instead of 20, to be quick) reproduces its EACE
    and the mean action error printed beside it."""
    cedm = cedm_or_skip()
    c = CARDS["hopper-medium/dt"]
    args = shlex.split(c["eval"]["command"])[1:]
    args[args.index("--episodes") + 1] = "1"
    r = subprocess.run([cedm, *args, "--json", "--threads", "1"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    e = json.loads(r.stdout)["eace"]
    assert e["eace"] == pytest.approx(c["eval"]["eace"], abs=1e-3)
    assert e["mean_error"] == pytest.approx(c["eval"]["mean_action_error"], abs=1e-3)


@pytest.mark.parametrize("key", sorted(CARDS))
def test_each_policy_has_its_own_heldout_file_and_it_is_the_runs(key):
    """A policy's held-out file is the one its run wrote: the episodes its config holds out are
    the file's (a shared file went stale when one kind was retrained on other data), and a card
    from the study names a trial whose result file is committed."""
    from safetensors import safe_open

    c = CARDS[key]
    with safe_open(str(ROOT / c["policy"]), "np") as f:
        mine = sorted(h["episode"] for h in json.loads(f.metadata()["config"])["heldout"])
    with safe_open(str(ROOT / c["heldout"]), "np") as f:
        theirs = sorted(json.loads(f.metadata()["dataset"])["episodes"])
    assert mine == theirs, (key, mine, theirs)
    if "study" in c:
        lines = (ROOT / c["study"]["results"]).read_text().splitlines()
        assert any(json.loads(ln)["steps"] == c["training_steps"] for ln in lines), key
