"""The study's sweep on a local Ray runtime: a tiny grid (two trials of 4 steps, evaluated after 2
and 4) trains, exports and evaluates with the real `cedm eval`; a stopped sweep picks up where it
stopped, and a finished one runs nothing again."""

import io
import re
import shutil

import pytest
import torch
from cedm_export.study import N_TARGETS, Study, StudyError, load_grid, missing_datasets, restore, save
from cedm_export.sweep import sweep
from commands import cedm_bin
from test_train import dataset

GRID = """
[defaults]
steps = 4
eval_every = 2
episodes = 1
data = "data"

[[cell]]
env = "hopper"
levels = ["tiny"]
kinds = ["dt", "cedt"]
seeds = [0]
recipe = { hidden = 16, layers = 1, batch_size = 4, warmup = 2 }
"""


@pytest.fixture
def root(tmp_path):
    (tmp_path / "data").mkdir()
    dataset(tmp_path / "data" / "hopper-tiny.safetensors")
    (tmp_path / "grid.toml").write_text(GRID)
    return tmp_path


def test_a_tiny_grid_runs_on_local_ray_and_is_never_rerun(root):
    log = io.StringIO()
    # stopped after one segment, as a killed sweep would be; its checkpoint saved for the next
    # machine, whose runs/ is empty; the next run there finishes the rest from that checkpoint
    assert sweep(root / "grid.toml", root=root, cedm=cedm_bin(), out=log, max_segments=1) == 1
    trials, _ = load_grid(root / "grid.toml")
    study = Study(root, cedm=cedm_bin())
    saved = save(study, trials)
    assert [p.name for p in saved] == [f"{trials[0].id}.pt"]
    shutil.rmtree(root / "runs")
    restore(study, trials[0])
    assert torch.load(root / "runs" / "study" / trials[0].id / "checkpoint.pt", weights_only=False)["step"] == 2
    assert sweep(root / "grid.toml", root=root, cedm=cedm_bin(), out=log) == 3
    for t in trials:
        lines = study.lines(t)
        # the learning curve's point (best target) after step 2, every held-out target after 4
        assert [ln["steps"] for ln in lines] == [2] + [4] * N_TARGETS
        assert [ln["target_index"] for ln in lines] == [0] + list(range(N_TARGETS))
        for ln in lines:
            assert ln["kind"] == t.kind and ln["seed"] == 0 and ln["generator"] == "test-gen 1"
            assert ln["recipe"]["hidden"] == 16 and ln["episodes"] == 1
            for k in ("return_mean", "normalized_mean", "w1", "kl", "tv", "cpu", "commit", "train_wall_seconds"):
                assert k in ln, k
        assert "eace" in lines[0] and "mean_action_error" in lines[0]
        # the best target's lines keep what the report's Figure 2 draws
        for ln in lines:
            assert ("histogram" in ln) == (ln["target_index"] == 0)
            if ln["target_index"] == 0:
                h = ln["histogram"]
                assert len(h["edges"]) == len(h["rollout"]) + 1 == len(h["target"]) + 1
                assert abs(sum(h["rollout"]) - 1) < 1e-9 and abs(sum(h["target"]) - 1) < 1e-6
                assert len(ln["episode_returns"]) == ln["episodes"]
                assert abs(sum(ln["episode_returns"]) / ln["episodes"] - ln["return_mean"]) < 1e-6
        assert study.finished(t)
    assert save(study, trials) == [] and not list((root / "study" / "checkpoints").glob("*.pt"))
    before = {t.id: study.results_path(t).read_text() for t in trials}
    assert sweep(root / "grid.toml", root=root, cedm=cedm_bin(), out=log) == 0
    assert before == {t.id: study.results_path(t).read_text() for t in trials}
    assert "2/2 trials finished" in log.getvalue()


def test_hist_modes_give_each_histogram_kind_one_trial_per_mode_in_one_cell(tmp_path):
    g = tmp_path / "g.toml"
    g.write_text(
        "[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\n"
        "[[cell]]\nenv = 'hopper'\nlevels = ['medium-replay']\nkinds = ['dt', 'cedt']\nseeds = [0, 1]\n"
        "hist_modes = ['cdt', 'normalized']\n"
    )
    trials, _ = load_grid(g)
    assert [(t.id, t.cell, t.hist_mode) for t in trials] == [
        ("hopper-medium-dt-s0", 0, "cdt"),
        ("hopper-medium-replay-dt-s0", 1, "cdt"),
        ("hopper-medium-replay-dt-s1", 1, "cdt"),
        ("hopper-medium-replay-cedt-s0", 1, "cdt"),
        ("hopper-medium-replay-cedt-s1", 1, "cdt"),
        ("hopper-medium-replay-cedt-normalized-s0", 1, "normalized"),
        ("hopper-medium-replay-cedt-normalized-s1", 1, "normalized"),
    ]


def test_a_cell_with_a_lead_runs_ahead_until_its_trials_reach_it(tmp_path):
    """Cell 0 (one trial at 70k) and cell 1 (lead 30k; trials at 40k, 30k, 0, 10k): the cell-1
    trials short of 30k go first, fewest steps first; then cell 0; then the rest of cell 1."""
    from cedm_export.sweep import order

    g = tmp_path / "g.toml"
    g.write_text(
        "[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\n"
        "[[cell]]\nenv = 'hopper'\nlevels = ['medium-replay']\nkinds = ['dt', 'cedt']\nseeds = [1, 2]\nlead = 30000\n"
    )
    trials, _ = load_grid(g)
    done = dict(zip([t.id for t in trials], [70_000, 40_000, 0, 30_000, 10_000], strict=True))
    assert [t.id for t in order(trials, done, trials)] == [
        "hopper-medium-replay-dt-s2",
        "hopper-medium-replay-cedt-s2",
        "hopper-medium-dt-s0",
        "hopper-medium-replay-cedt-s1",
        "hopper-medium-replay-dt-s1",
    ]
    # without the lead: the cells in the order written
    g.write_text(g.read_text().replace("lead = 30000\n", ""))
    trials, _ = load_grid(g)
    assert [t.id for t in order(trials, done, trials)][:2] == ["hopper-medium-dt-s0", "hopper-medium-replay-dt-s2"]
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\nlead = -1\n")
    with pytest.raises(StudyError, match="lead -1 must be between 0 and steps"):
        load_grid(g)


def test_grid_mistakes_are_named(tmp_path):
    g = tmp_path / "g.toml"
    with pytest.raises(StudyError, match="does not exist"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\n")
    with pytest.raises(StudyError, match="no 'seeds'"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['gpt']\nseeds = [0]\n")
    with pytest.raises(StudyError, match="kind 'gpt'"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0, 0]\n")
    with pytest.raises(StudyError, match="appears twice"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\nstep = 5\n")
    with pytest.raises(StudyError, match="unknown keys step"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\nhist_modes = ['cdf']\n")
    with pytest.raises(StudyError, match="hist mode 'cdf'"):
        load_grid(g)
    g.write_text("[[cell]]\nenv = 'hopper'\nlevels = ['nope']\nkinds = ['dt']\nseeds = [0]\n")
    # the fix names the one file this grid lacks, as a command that makes just it
    missing = re.escape(str(tmp_path / "data" / "hopper-nope.safetensors"))
    with pytest.raises(StudyError, match=f"`make data` \\(or `.*datagen --env hopper --level nope --out {missing}`"):
        sweep(g, root=tmp_path)


def test_the_datasets_a_grid_lacks_are_listed_once_each_for_make_study_to_generate(root):
    # the tiny level is there; medium-replay is wanted by two cells, medium by one
    (root / "g.toml").write_text(
        GRID
        + "\n[[cell]]\nenv = 'hopper'\nlevels = ['medium-replay', 'tiny']\nkinds = ['dt']\nseeds = [1]\n"
        + "\n[[cell]]\nenv = 'hopper'\nlevels = ['medium', 'medium-replay']\nkinds = ['cedt']\nseeds = [1]\n"
    )
    trials, data = load_grid(root / "g.toml")
    got = missing_datasets(Study(root, data=data), trials)
    assert got == [
        ("hopper", "medium-replay", root / "data" / "hopper-medium-replay.safetensors"),
        ("hopper", "medium", root / "data" / "hopper-medium.safetensors"),
    ]


def test_the_protocol_ablation_is_a_trial_of_its_own(tmp_path):
    """The same kind, level and seed with the targets kept in training has its own id (so its
    results and run folder never mix with the held-out trial's) and hands keep_targets to train."""
    g = tmp_path / "g.toml"
    cell = "[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt']\nseeds = [0]\n"
    g.write_text(cell + "\n" + cell + "recipe = { keep_targets = true }\n")
    trials, _ = load_grid(g)
    assert [t.id for t in trials] == ["hopper-medium-dt-s0", "hopper-medium-dt-kept-s0"]
    assert dict(trials[1].recipe) == {"keep_targets": True} and trials[0].recipe == ()


def test_a_final_segment_is_done_only_with_every_target(tmp_path):
    """A trial of 2 segments: its middle one is done with the learning-curve line, its last only
    with all N_TARGETS lines, so a sweep killed while evaluating the last targets reruns them."""
    from cedm_export.study import Trial

    study = Study(tmp_path)
    t = Trial(kind="dt", env="hopper", level="medium", seed=0, steps=20, eval_every=10)

    def lines(n_last):
        return [{"steps": 10, "target_index": 0}] + [{"steps": 20, "target_index": i} for i in range(n_last)]

    for n_last, done in [(0, 10), (1, 10), (N_TARGETS - 1, 10), (N_TARGETS, 20)]:
        study.results_path(t).unlink(missing_ok=True)
        study.append(t, lines(n_last))
        assert study.done_steps(t) == done, n_last
        assert study.finished(t) == (done == 20)
    study.results_path(t).unlink()
    study.append(t, [])
    assert study.done_steps(t) == 0


def test_a_cell_in_turn_finishes_a_started_trial_before_the_next(tmp_path):
    """`in_turn`: the trial furthest on goes first (one checkpoint in flight), then the grid's
    order; without it the seeds advance level."""
    from cedm_export.sweep import order

    g = tmp_path / "g.toml"
    g.write_text(
        "[[cell]]\nenv = 'hopper'\nlevels = ['medium']\nkinds = ['dt', 'cedt']\nseeds = [0, 1]\nin_turn = true\n"
    )
    trials, _ = load_grid(g)
    ids = [t.id for t in trials]
    assert ids == ["hopper-medium-dt-s0", "hopper-medium-dt-s1", "hopper-medium-cedt-s0", "hopper-medium-cedt-s1"]
    fresh = dict.fromkeys(ids, 0)
    assert [t.id for t in order(trials, fresh, trials)] == ids
    started = {**fresh, "hopper-medium-cedt-s0": 10_000}
    assert [t.id for t in order(trials, started, trials)][0] == "hopper-medium-cedt-s0"
    g.write_text(g.read_text().replace("in_turn = true\n", ""))
    trials, _ = load_grid(g)
    assert [t.id for t in order(trials, started, trials)][-1] == "hopper-medium-cedt-s0"


def test_a_segment_counts_the_steps_it_trained_from_the_checkpoint(root):
    """A trial restored from a committed checkpoint (no log beside it) and finalised at the step it
    holds trains nothing: its segment reports 0 steps trained, so the sweep's estimate skips it
    (it had counted every step from 0)."""
    from cedm_export.study import checkpoint_step, run_segment

    trials, _ = load_grid(root / "grid.toml")
    study = Study(root, cedm=cedm_bin())
    t = trials[0]
    assert run_segment(study, t)[3] == 2  # 0 -> 2
    assert checkpoint_step(study.runs / t.id / "checkpoint.pt") == 2
    (study.runs / t.id / "log.jsonl").unlink()
    # the last segment's evaluation only: drop its result lines as a sweep killed mid-way would
    assert run_segment(study, t)[3] == 2  # 2 -> 4, with no log to read the start from
    lines = study.results_path(t).read_text().splitlines()
    study.results_path(t).write_text("\n".join(lines[:-3]) + "\n")  # a final segment cut short
    assert run_segment(study, t)[1:4:2] == (4, 0)
    assert checkpoint_step(root / "nope.pt") == 0
