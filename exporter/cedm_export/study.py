"""The study: the paper's recipe trained trial by trial, each trial in segments of `eval_every`
steps, each segment ended by an export and `cedm eval --json`, one result line per (policy,
target) in `study/results/<trial>.jsonl`.

A trial is (kind, env, level, seed, hist_mode, recipe overrides) trained to `steps`; its id names
the kind, env, level, seed, a `normalized` hist mode and `keep_targets` (`-kept`). Its run folder
(`runs/study/<trial>/`: checkpoint.pt, log.jsonl, heldout.safetensors, policy.safetensors) is
git-ignored and resumable; its results file is small and committed. A segment whose results
lines exist is never trained or evaluated again, so a stopped study picks up where it stopped,
and a finished trial is never rerun. Each results file is rewritten whole and renamed
(`files.atomic`), so a kill at any moment leaves the old file or the new one.

Evaluation follows CDT: after every segment the best held-out episode (`heldout:0`) is the
target (the learning curve); after the last one, every held-out target (`heldout:0..9`, the 5
best and the 5 around the median) and EACE over the held-out episodes. The sweep engine is Ray
(`sweep.py`); this file knows nothing of it.
"""

import json
import os
import shutil
import subprocess
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import tomllib
from safetensors import safe_open

from . import archs
from .cbuild import cpu_model
from .errors import CedmError
from .files import json_text, write_text

N_TARGETS = 10  # train.N_HELD best + N_HELD median


class StudyError(CedmError):
    """A grid or study input that cannot be used; the message names it and the fix."""


@dataclass(frozen=True)
class Trial:
    kind: str
    env: str
    level: str
    seed: int
    steps: int = 100_000
    eval_every: int = 10_000
    episodes: int = 20
    hist_mode: str = "cdt"
    # overrides of the recipe (a tiny grid's sizes; empty for the paper's recipe)
    recipe: tuple = field(default_factory=tuple)
    # the grid cell it came from: the sweep runs cells in order (compare=False: not part of the trial)
    cell: int = field(default=0, compare=False)
    # until it has this many steps the trial runs ahead of every cell's (the grid's `lead`: a
    # cell whose trials should reach a step count before earlier cells go on; scheduling only)
    lead: int = field(default=0, compare=False)
    # the grid's `in_turn`: within its cell a started trial goes on to its steps before the next
    # one starts (one checkpoint in flight, not one per trial; scheduling only)
    in_turn: bool = field(default=False, compare=False)

    @property
    def id(self):
        mode = "-normalized" if self.hist_mode == "normalized" else ""
        # the protocol ablation (targets left in training) is another trial of the same cell
        kept = "-kept" if dict(self.recipe).get("keep_targets") else ""
        return f"{self.env}-{self.level}-{self.kind}{mode}{kept}-s{self.seed}"

    def segments(self):
        """The step counts after which the trial is evaluated, the last one `steps`."""
        ends = list(range(self.eval_every, self.steps, self.eval_every))
        return ends + [self.steps]


def load_grid(path):
    """Trials of a grid file (TOML): `[defaults]` and one `[[cell]]` per block of trials, each with
    `env`, `levels`, `kinds`, `seeds` and optionally any Trial field. Cells expand in order.
    `hist_modes = ["cdt", "normalized"]` in place of `hist_mode` gives each histogram kind one trial
    per mode, in the same cell (so their curves advance together); return-conditioned kinds get one."""
    path = Path(path)
    try:
        g = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise StudyError(f"grid file {path} does not exist; see study/grid.toml for the form") from None
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"grid file {path} is not valid TOML: {e}") from None
    defaults = g.get("defaults", {})
    trials, seen = [], set()
    for i, cell in enumerate(g.get("cell", [])):
        c = {**defaults, **cell}
        for key in ("env", "levels", "kinds", "seeds"):
            if key not in c:
                raise StudyError(f"{path}: cell {i} has no '{key}'")
        extra = {k: v for k, v in c.items() if k not in ("env", "levels", "kinds", "seeds", "data", "hist_modes")}
        unknown = set(extra) - {"steps", "eval_every", "episodes", "hist_mode", "recipe", "lead", "in_turn"}
        if unknown:
            raise StudyError(f"{path}: cell {i} has unknown keys {', '.join(sorted(unknown))}")
        modes = cell.get("hist_modes", [c.get("hist_mode", "cdt")])
        if "hist_modes" in cell and "hist_mode" in cell:
            raise StudyError(f"{path}: cell {i} has both 'hist_mode' and 'hist_modes'; keep one")
        for m in modes:
            if m not in ("cdt", "normalized"):
                raise StudyError(f"{path}: cell {i}: hist mode '{m}' is not one of cdt, normalized")
        extra.pop("hist_mode", None)
        extra["recipe"] = tuple(sorted(extra.get("recipe", {}).items()))
        for level in c["levels"]:
            for kind in c["kinds"]:
                if kind not in archs.NAMES:
                    raise StudyError(f"{path}: cell {i}: kind '{kind}' is not one of {', '.join(archs.NAMES)}")
                # a return-conditioned kind has no histogram: one trial, whatever the modes
                for mode in modes if archs.get(kind).histogram else ["cdt"]:
                    for seed in c["seeds"]:
                        t = Trial(kind=kind, env=c["env"], level=level, seed=int(seed), cell=i, hist_mode=mode, **extra)
                        if t.steps < 1 or t.eval_every < 1 or t.episodes < 1:
                            raise StudyError(f"{path}: trial {t.id}: steps, eval_every and episodes must be >= 1")
                        if not 0 <= t.lead <= t.steps:
                            raise StudyError(f"{path}: trial {t.id}: lead {t.lead} must be between 0 and steps")
                        if t.id in seen:
                            raise StudyError(f"{path}: trial {t.id} appears twice")
                        seen.add(t.id)
                        trials.append(t)
    if not trials:
        raise StudyError(f"grid file {path} has no [[cell]] with trials")
    return trials, defaults.get("data", "data")


class Study:
    """Where a study lives: `root/study/results/` (committed), `root/runs/study/` (ignored), the
    datasets in `data`, and the `cedm` binary that evaluates."""

    def __init__(self, root, data="data", cedm="target/release/cedm"):
        self.root = Path(root)
        self.data = self.root / data
        self.cedm = str(self.root / cedm) if not Path(cedm).is_absolute() else cedm
        self.results = self.root / "study" / "results"
        self.runs = self.root / "runs" / "study"

    def results_path(self, trial):
        return self.results / f"{trial.id}.jsonl"

    def lines(self, trial):
        p = self.results_path(trial)
        return [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()] if p.exists() else []

    def done_steps(self, trial):
        """The last segment whose evaluation is complete (0 before any)."""
        lines_at = Counter(ln["steps"] for ln in self.lines(trial))  # the file read once
        # a segment is complete with its learning-curve line, the last one with all N_TARGETS
        done = [s for s in trial.segments() if lines_at[s] >= (N_TARGETS if s == trial.steps else 1)]
        return max(done, default=0)

    def finished(self, trial):
        return self.done_steps(trial) == trial.steps

    def dataset_path(self, trial):
        return self.data / f"{trial.env}-{trial.level}.safetensors"

    def dataset(self, trial):
        p = self.dataset_path(trial)
        if not p.exists():
            how = f"target/release/cedm datagen --env {trial.env} --level {trial.level} --out {p}"
            raise StudyError(f"{p} is missing: run `make data` (or `{how}`)")
        return p

    def append(self, trial, new):
        """Add result lines to the trial's file: the whole file rewritten, then renamed."""
        self.results.mkdir(parents=True, exist_ok=True)
        old = self.results_path(trial).read_text() if self.results_path(trial).exists() else ""
        add = "".join(json_text(ln, "study result line", sort_keys=True) + "\n" for ln in new)
        write_text(self.results_path(trial), old + add)


def commit(root):
    """The commit the trial's code is from: CEDM_STUDY_COMMIT when the sweep runs a frozen copy of
    the exporter (as `make study` does, so that edits to the tree do not reach a running sweep),
    else the repository's HEAD."""
    if os.environ.get("CEDM_STUDY_COMMIT"):
        return os.environ["CEDM_STUDY_COMMIT"]
    try:
        git = ["git", "-C", str(root), "rev-parse", "--short=12", "HEAD"]
        out = subprocess.run(git, capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def generator(dataset):
    with safe_open(str(dataset), "np") as f:
        meta = json.loads((f.metadata() or {}).get("dataset", "{}"))
    return meta.get("generator", "unknown") if isinstance(meta, dict) else "unknown"


def run_segment(study, trial, threads=1):
    """Train `trial` to its next evaluation point (resuming its checkpoint), export, evaluate, and
    append the results. Returns (trial id, steps now done, seconds spent, steps trained (from the
    step its checkpoint held: 0 for a segment that only evaluates)); a finished trial returns at
    once."""
    from .train import train

    done = study.done_steps(trial)
    if done == trial.steps:
        return trial.id, done, 0.0, 0
    end = next(s for s in trial.segments() if s > done)
    dataset = study.dataset(trial)
    run = study.runs / trial.id
    policy = run / "policy.safetensors"
    restore(study, trial)
    start = checkpoint_step(run / "checkpoint.pt")
    t0 = time.perf_counter()
    summary = train(
        trial.kind,
        str(dataset),
        trial.env,
        str(run),
        seed=trial.seed,
        threads=threads,
        resume=True,
        resume_or_start=True,
        export_out=str(policy),
        force=True,
        hist_mode=trial.hist_mode,
        progress=False,
        steps=end,
        **dict(trial.recipe),
    )
    targets = range(N_TARGETS) if end == trial.steps else range(1)
    have = {(ln["steps"], ln["target_index"]) for ln in study.lines(trial)}
    base = dict(
        trial=trial.id,
        kind=trial.kind,
        env=trial.env,
        level=trial.level,
        dataset=str(dataset.relative_to(study.root)) if dataset.is_relative_to(study.root) else str(dataset),
        generator=generator(dataset),
        seed=trial.seed,
        hist_mode=trial.hist_mode,
        steps=end,
        recipe=dict(summary["recipe"]),
        train_wall_seconds=summary["wall_seconds"],
        cpu=cpu_model(),
        commit=commit(study.root),
    )
    new = []
    for i in targets:
        if (end, i) in have:
            continue
        ev = evaluate(study, policy, run / "heldout.safetensors", i, trial.episodes, eace=(i == 0), threads=threads)
        new.append({**base, **ev})
    study.append(trial, new)
    return trial.id, end, time.perf_counter() - t0, end - min(start, end)


def checkpoint_step(path):
    """The step a run's checkpoint holds (0 without one). Read from the checkpoint, not the log:
    a checkpoint restored from study/checkpoints comes without its log, and a segment that only
    evaluates (a trial finalised at the step its checkpoint holds) trains no step, so that the
    sweep's time estimate counts only the steps really trained."""
    if not Path(path).exists():
        return 0
    import torch

    return int(torch.load(path, map_location="cpu", weights_only=False)["step"])


def saved_path(study, trial):
    return study.root / "study" / "checkpoints" / f"{trial.id}.pt"


def restore(study, trial):
    """A trial with no checkpoint in runs/ (a fresh machine) continues from the one `save`
    committed, if there is one."""
    run, saved = study.runs / trial.id, saved_path(study, trial)
    if not (run / "checkpoint.pt").exists() and saved.exists():
        run.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(saved, run / "checkpoint.pt")


def save(study, trials):
    """Copy each unfinished trial's checkpoint into study/checkpoints/ (committed, so that the
    next machine resumes it); a finished trial's is removed. Returns the paths written."""
    out = []
    for t in trials:
        ck, saved = study.runs / t.id / "checkpoint.pt", saved_path(study, t)
        if study.finished(t):
            saved.unlink(missing_ok=True)
        elif ck.exists():
            saved.parent.mkdir(parents=True, exist_ok=True)
            tmp = saved.with_name(f".{saved.name}.tmp")
            shutil.copyfile(ck, tmp)
            os.replace(tmp, saved)
            out.append(saved)
    return out


def evaluate(study, policy, heldout, index, episodes, eace, threads=1):
    """`cedm eval --json` against held-out target `index`, reduced to a result line's metrics
    (docs/json.md; an episode's and a target's length is `steps`, `length` before that vocabulary)."""
    cmd = [study.cedm, "eval", "--policy", str(policy), "--target", f"heldout:{index}", "--episodes", str(episodes)]
    cmd += ["--json", "--threads", str(threads)]
    if eace:
        cmd += ["--eace-dataset", str(heldout)]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode != 0:
        raise StudyError(f"`{' '.join(cmd)}` failed ({out.returncode}): {out.stderr.strip()}")
    r = json.loads(out.stdout)
    m = r["metrics"]
    eps = r["episodes"]
    line = dict(
        target_index=index,
        target=r["target"]["name"],
        target_return=r["target"]["return"],
        target_length=r["target"].get("steps", r["target"].get("length")),
        episodes=len(eps),
        return_mean=r["return_mean"],
        return_std=r["return_std"],
        normalized_mean=r["normalized_mean"],
        normalized_std=r["normalized_std"],
        length_mean=sum(e.get("steps", e.get("length", 0)) for e in eps) / len(eps),
        w1=m["w1"],
        w1_episode_mean=m["w1_episode_mean"],
        w1_episode_std=m["w1_episode_std"],
        kl=m["kl"],
        tv=m["tv"],
        eval_seconds=round(time.perf_counter() - t0, 2),
    )
    if eace:
        line["eace"] = r["eace"]["eace"]
        line["mean_action_error"] = r["eace"]["mean_error"]
    if index == 0:  # what the report's Figure 2 draws: the histograms and each episode's return
        h = r["histogram"]
        n = sum(h["rollout"])
        line["histogram"] = dict(
            feature_index=h["feature_index"],
            edges=h["edges"],
            rollout=[c / n for c in h["rollout"]] if n else h["rollout"],
            target=h["target"],
        )
        line["episode_returns"] = [e["return"] for e in eps]
        line["episode_steps"] = [e.get("steps", e.get("length", 0)) for e in eps]
    return line


def missing_datasets(study, trials):
    """(env, level, path) of each dataset the trials need that is not there, once each, in the
    grid's order: what `make study` has `cedm datagen` make on a fresh machine."""
    out = []
    for t in trials:
        p = study.dataset_path(t)
        if not p.exists() and (t.env, t.level, p) not in out:
            out.append((t.env, t.level, p))
    return out


def progress(study, trials):
    """(done, left) segments, and the trials finished."""
    total = sum(len(t.segments()) for t in trials)
    done = sum(sum(1 for s in t.segments() if s <= study.done_steps(t)) for t in trials)
    return done, total - done, sum(1 for t in trials if study.finished(t))
