"""`python -m cedm_export report`: docs/results.md from the study's committed results
(study/results/*.jsonl), in the paper's layout, with the paper's own figures beside ours.

Everything in the document is computed here from the result lines; nothing is typed in by hand
but the paper's figures (`PAPER`, from its tables 1-3 and 10-15, mean ± std over 5 seeds, D4RL
data). A cell of ours is the mean ± std over the seeds that reached the cell's step count; the
step count is said beside it, since a study stopped early leaves cells at fewer steps.
"""

import json
import os
import statistics
from collections import defaultdict
from pathlib import Path

from . import archs, paper
from .files import write_text

LEVELS = ("medium", "medium-expert", "medium-replay")
SHORT = {"medium": "Med", "medium-expert": "Med-Exp", "medium-replay": "Med-Rep"}
ENVS = ("halfcheetah", "hopper", "walker2d")
PAIRS = archs.CE_PAIRS  # (cedt, dt), (cedc, dc), (cedmamba, dmamba)
TABLES = {ce: i + 1 for i, (ce, _) in enumerate(PAIRS)}  # the paper's table of each pair (W1 and return)
SHORT_ENV = {"halfcheetah": "HC", "hopper": "Hp", "walker2d": "Wk"}


def load(results):
    lines = []
    for p in sorted(Path(results).glob("*.jsonl")):
        lines += [json.loads(ln) for ln in p.read_text().splitlines() if ln.strip()]
    return lines


def ms(xs, digits=2):
    if not xs:
        return "—"
    m = statistics.fmean(xs)
    s = statistics.stdev(xs) if len(xs) > 1 else 0.0
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def mode(ln):
    """A line's variant within its (kind, env, level): the hist mode, and `+kept` for the protocol
    ablation (`keep_targets`: the targets left in training), which is another cell."""
    kept = "+kept" if ln.get("recipe", {}).get("keep_targets") else ""
    return ln["hist_mode"] + kept


def mode_words(mode):
    """A variant in a trial's label: nothing for the reference's `cdt` histograms with CDT's
    held-out targets, else " normalized" and/or " kept" (two trials of a cell never share one)."""
    hist, _, kept = mode.partition("+")
    return (" normalized" if hist == "normalized" else "") + (f" {kept}" if kept else "")


def steps_text(s):
    """A step count as the tables print it: thousands as `30k`, fewer steps as they are."""
    if s >= 1000:
        return f"{s / 1000:g}k"
    return f"{s} step" + ("" if s == 1 else "s")


def by_cell(lines):
    """(kind, env, level, mode) -> {seed: {steps: line}}, best target (heldout:0)."""
    by = defaultdict(lambda: defaultdict(dict))
    for ln in lines:
        if ln["target_index"] == 0:
            by[(ln["kind"], ln["env"], ln["level"], mode(ln))][ln["seed"]][ln["steps"]] = ln
    return by


def at_common_step(by, keys, at=None):
    """Each cell of `keys` at one step count, as {"steps": S, "seeds": {seed: line}} per key: at
    `at` over the seeds that reached it, where every key has a seed there; else the largest step
    count that every seed of every key reached. None where they share none (or a key is absent)."""
    if not all(k in by for k in keys):
        return None
    if at is not None and all(any(at in v for v in by[k].values()) for k in keys):
        return [{"steps": at, "seeds": {seed: v[at] for seed, v in by[k].items() if at in v}} for k in keys]
    common = set.intersection(*(set(v) for k in keys for v in by[k].values()))
    if not common:
        return None
    s = max(common)
    return [{"steps": s, "seeds": {seed: v[s] for seed, v in by[k].items()}} for k in keys]


def final_cells(lines, at=None):
    """(kind, env, level, hist_mode) -> {"steps": S, "seeds": {seed: line}}, best target
    (heldout:0): at `at` where the cell reached it, else at the largest step count every seed of
    the cell reached."""
    by = by_cell(lines)
    cells = {}
    for key in by:
        c = at_common_step(by, [key], at)
        if c:
            cells[key] = c[0]
    return cells


def _paired_changes(seeds, at, later, metric):
    """For each step of `later`, the mean over the seeds that reached it of metric(step) - metric(at)."""
    return [statistics.fmean(v[s][metric] - v[at][metric] for v in seeds if s in v) for s in later]


def flat_table(lines, at):
    """Whether the curves have flattened by `at`: per cell of the CE/baseline pairs, the return and
    W1 at `at` (mean ± std over its seeds), and for every later evaluated step the change from
    `at`, seed by seed (the mean over the seeds that reached both): the best and the mean of those
    changes, and how many later steps return more than at `at` by more than the seeds' std there."""
    by = by_cell(lines)
    rows, later_better = [], 0
    keys = [k for _, ka, kb in ce_pairs() for k in (ka, kb) if ka in by and kb in by]
    for key in keys:
        seeds = [v for v in by[key].values() if at in v]
        later = sorted({s for v in seeds for s in v if s > at})
        if not seeds or not later:
            continue
        r0 = [v[at]["normalized_mean"] for v in seeds]
        w0 = [v[at]["w1"] for v in seeds]
        dr = _paired_changes(seeds, at, later, "normalized_mean")
        dw = _paired_changes(seeds, at, later, "w1")
        spread = statistics.stdev(r0) if len(r0) > 1 else 0.0
        above = sum(d > spread for d in dr)
        later_better += above > 0
        kind, env, lv, _ = key
        span = f"{steps_text(later[0])}-{steps_text(later[-1])}"
        rows.append(
            f"| {env}-{lv} {kind} | {ms(r0, 1)} / {ms(w0)} ({len(seeds)}) | {span} "
            f"({len(later)}) | {max(dr):+.1f} / {statistics.fmean(dr):+.1f} | {min(dw):+.2f} / "
            f"{statistics.fmean(dw):+.2f} | {above} |"
        )
    if not rows:
        return []
    out = [f"### Have the curves flattened by {steps_text(at)}?", ""]
    out.append(
        f"Each cell at {steps_text(at)} (mean ± std over its seeds there, n), and the change from there at every later "
        "step it was evaluated at, seed by seed (each step the mean change over the seeds that reached it): the "
        f"best and the mean change, and how many later steps return more than at {steps_text(at)} by more than the "
        f"seeds' std there. {later_better} of {len(rows)} cells have such a step."
    )
    out.append("")
    out.append(
        f"| cell | at {steps_text(at)}: return / W1 (n) | later steps (n) | return change: best / mean | "
        "W1 change: best / mean | later steps above |"
    )
    out.append("|---|---|---|---|---|---|")
    return out + rows + [""]


def curves(lines):
    """(env, level, kind, hist_mode, seed) -> [(steps, normalised, w1)] on the best target."""
    out = defaultdict(list)
    for ln in lines:
        if ln["target_index"] == 0:
            out[(ln["env"], ln["level"], ln["kind"], mode(ln), ln["seed"])].append(
                (ln["steps"], ln["normalized_mean"], ln["w1"])
            )
    return {k: sorted(v) for k, v in out.items()}


def plot_curves(cs, path):
    plt = _pyplot()
    groups = sorted({(e, lv) for e, lv, *_ in cs})
    fig, axes = plt.subplots(2, len(groups), figsize=(5 * len(groups), 6), squeeze=False)
    for j, (env, level) in enumerate(groups):
        for (e, lv, kind, mode, seed), pts in sorted(cs.items()):
            if (e, lv) != (env, level):
                continue
            label = f"{kind}{mode_words(mode)} seed {seed}"
            steps = [p[0] / 1000 for p in pts]
            style = "-" if kind.startswith("ce") else "--"
            axes[0][j].plot(steps, [p[1] for p in pts], style, marker="o", label=label)
            axes[1][j].plot(steps, [p[2] for p in pts], style, marker="o", label=label)
        axes[0][j].set_title(f"{env}-{level}")
        axes[0][j].set_ylabel("normalised return (best target)")
        axes[1][j].set_ylabel("W1 to the best target")
        axes[1][j].set_xlabel("training steps (thousands)")
        axes[0][j].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, format="svg", metadata={"Date": None})
    plt.close(fig)


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    matplotlib.rcParams["svg.hashsalt"] = "cedm"  # the same SVG bytes for the same results
    import matplotlib.pyplot as plt

    return plt


def plot_figure2(ln, path):
    """The paper's Figure 2 from one result line: the rollout's and the target's x-velocity
    histograms side by side, and each episode's return."""
    plt = _pyplot()
    h = ln["histogram"]
    e = h["edges"]
    centres = [(a + b) / 2 for a, b in zip(e[:-1], e[1:], strict=True)]
    w = (e[1] - e[0]) * 0.4
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 3.6))
    ax.bar([c - w / 2 for c in centres], h["rollout"], width=w, label=f"rollouts ({ln['episodes']} episodes)")
    ax.bar([c + w / 2 for c in centres], h["target"], width=w, label=f"target ({ln['target']})")
    ax.set_xlabel("x-velocity")
    ax.set_ylabel("fraction of steps")
    ax.set_title(f"W1 {ln['w1']:.3f}, KL {ln['kl']:.3f}, TV {ln['tv']:.3f}", fontsize=10)
    ax.legend(fontsize=8)
    rets = ln["episode_returns"]
    bx.bar(range(len(rets)), rets)
    bx.axhline(ln["target_return"], color="k", linestyle="--", label=f"target return {ln['target_return']:.0f}")
    bx.set_xticks(range(len(rets)))
    bx.set_xlabel("episode")
    bx.set_ylabel("return")
    bx.set_title(f"normalised {ln['normalized_mean']:.1f} ± {ln['normalized_std']:.1f}", fontsize=10)
    bx.legend(fontsize=8)
    fig.suptitle(f"{ln['trial']} at {steps_text(ln['steps'])} steps, in {ln['env']}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, format="svg", metadata={"Date": None})
    plt.close(fig)


def figure2_section(cells, figures, doc_dir):
    """Figure 2 for the best seed (highest normalised return) of each cell at its step count."""
    out = ["## Figure 2, the best seed of each cell", ""]
    out.append(
        "Each cell's best seed by normalised return, at the cell's step count, against the best target: "
        "the rollouts' x-velocity histogram (pooled over the episodes) beside the target's, and each "
        "episode's return."
    )
    out.append("")
    for old in Path(figures).glob("figure2-*.svg"):  # the report's own, from an earlier step count
        old.unlink()
    missing = []
    for key in sorted(cells):
        c = cells[key]
        seed, ln = max(c["seeds"].items(), key=lambda kv: kv[1]["normalized_mean"])
        if "histogram" not in ln:
            missing.append(f"{ln['trial']} at {steps_text(c['steps'])}")
            continue
        name = f"figure2-{ln['trial']}-{steps_text(c['steps'])}.svg"
        plot_figure2(ln, Path(figures) / name)
        rel = os.path.relpath(Path(figures) / name, doc_dir)
        out += [f"**{ln['trial']}** (seed {seed} of {len(c['seeds'])}, {steps_text(c['steps'])} steps)", ""]
        out += [f"![Figure 2, {ln['trial']}]({rel})", ""]
    if missing:
        out.append(
            "Not drawn, their result lines being older than the histograms they now keep (the trial's next "
            "evaluation brings it): " + ", ".join(missing) + "."
        )
        out.append("")
    return out


def _mean_std(cell, metric):
    xs = [ln[metric] for ln in cell["seeds"].values() if metric in ln]
    return (statistics.fmean(xs), statistics.stdev(xs) if len(xs) > 1 else 0.0) if xs else None


def _fmt(ms_pair, digits):
    if ms_pair is None:
        return "—"
    m, s = ms_pair
    return f"{m:.{digits}f}" + ("" if s is None else f" ± {s:.{digits}f}")


def paper_table(cells, metric, ce, base, title, digits=2):
    """One of the paper's tables in its layout: per env (HC, Hp, Wk) the three levels and their
    Average for the CE kind and its baseline, ours (mean ± std over the seeds at the reading step)
    over the paper's. The Average and Total are taken over the cells we have for both kinds, and
    the paper's over those same cells beside them, so a partial table compares like for like; the
    paper's own Total over all nine cells closes the table. None when we have no cell of the pair."""

    def ours_cell(k, env, lv):
        return cells.get((k, env, lv, "cdt"))

    have = {(env, lv) for env in ENVS for lv in LEVELS if ours_cell(ce, env, lv) and ours_cell(base, env, lv)}
    if not any(ours_cell(k, env, lv) for k in (ce, base) for env in ENVS for lv in LEVELS):
        return []
    lv_cols = " | ".join(SHORT[lv] for lv in LEVELS)
    out = [f"### {title}", ""]
    out.append(f"| | {ce} {lv_cols} | Average | {base} {lv_cols} | Average |")
    out.append("|---|" + "---|" * (2 * (len(LEVELS) + 1)))
    total = {("ours", k): 0.0 for k in (ce, base)} | {("paper", k): 0.0 for k in (ce, base)}
    paper_known = {k: True for k in (ce, base)}
    notes = []
    for env in ENVS:
        ours_row, paper_row = [], []
        for k in (ce, base):
            ours = [_mean_std(ours_cell(k, env, lv), metric) if ours_cell(k, env, lv) else None for lv in LEVELS]
            theirs = [paper.cell(metric, k, env, lv) for lv in LEVELS]
            common = [i for i, lv in enumerate(LEVELS) if (env, lv) in have and ours[i] is not None]
            avg = statistics.fmean(ours[i][0] for i in common) if common else None
            pav = None
            if common and all(theirs[i] is not None for i in common):
                pav = statistics.fmean(theirs[i][0] for i in common)
            elif common:
                paper_known[k] = False
            if avg is not None:
                total[("ours", k)] += avg
                total[("paper", k)] += pav or 0.0
            ours_row += [_fmt(x, digits) for x in ours] + ["—" if avg is None else f"{avg:.{digits}f}"]
            paper_row += [_fmt(x, digits) for x in theirs] + ["—" if pav is None else f"{pav:.{digits}f}"]
        if any(ours_cell(k, env, lv) for k in (ce, base) for lv in LEVELS):
            out.append(f"| {SHORT_ENV[env]} ours | " + " | ".join(ours_row) + " |")
        out.append(f"| {SHORT_ENV[env]} paper | " + " | ".join(paper_row) + " |")
        steps = sorted({ours_cell(k, env, lv)["steps"] for k in (ce, base) for lv in LEVELS if ours_cell(k, env, lv)})
        if steps:
            seeds = "/".join(
                str(len(ours_cell(k, env, lv)["seeds"])) if ours_cell(k, env, lv) else "0"
                for k in (ce, base)
                for lv in LEVELS
            )
            notes.append(f"{SHORT_ENV[env]} at {', '.join(map(steps_text, steps))} (seeds per cell: {seeds})")
    blank = " | " * len(LEVELS)
    if have:
        n = len(have)
        ours_t = [f"{total[('ours', k)]:.{digits}f}" for k in (ce, base)]
        paper_t = [f"{total[('paper', k)]:.{digits}f}" if paper_known[k] else "—" for k in (ce, base)]
        cells_n = f"{n} cell{'s' if n > 1 else ''}"
        out.append(f"| **Total, ours** ({cells_n}) |{blank}**{ours_t[0]}** |{blank}**{ours_t[1]}** |")
        out.append(f"| Total, paper, same cells |{blank}{paper_t[0]} |{blank}{paper_t[1]} |")
    printed = [paper.TOTAL.get(metric, {}).get(k) for k in (ce, base)]
    printed = ["—" if t is None else f"{t:.{digits}f}" for t in printed]
    out.append(f"| Total, paper, all 9 cells (as printed) |{blank}{printed[0]} |{blank}{printed[1]} |")
    out.append("")
    if notes:
        order = f"{ce} then {base}, Med / Med-Exp / Med-Rep"
        out.append("Ours: " + "; ".join(notes) + f". Seeds per cell in the order {order}.")
        out.append("")
    return out


def paper_tables(cells):
    """Tables 1-3 (W1 and return) and 7-15 (EACE, KL, TV) in the paper's layout, where we have a
    cell of the pair."""
    out = []
    specs = [
        ("w1", "W1 to the best target (lower is better)", 2, 0),
        ("normalized_mean", "Normalised return (higher is better)", 1, 0),
        ("eace", "EACE (lower is better)", 2, 6),
        ("kl", "KL(rollout || target) (lower is better)", 2, 9),
        ("tv", "TV (lower is better)", 2, 12),
    ]
    for metric, what, digits, offset in specs:
        for ce, base in PAIRS:
            n = TABLES[ce] + offset
            out += paper_table(cells, metric, ce, base, f"Table {n}, {ce} and {base}: {what}", digits)
    return out


def _beats(x, y, lower):
    """Whether mean(x) beats mean(y), and by more than the two spreads (one std each)."""
    mx, my = statistics.fmean(x), statistics.fmean(y)
    sx = statistics.stdev(x) if len(x) > 1 else 0.0
    sy = statistics.stdev(y) if len(y) > 1 else 0.0
    better = mx < my if lower else mx > my
    if len(x) < 2 or len(y) < 2:
        return ("better" if better else "worse") + " (one seed: spread unknown)"
    return ("better" if better else "worse") + ("" if abs(mx - my) > sx + sy else ", within the spread")


def _compare_rows(by, comparisons, at=None):
    """One row per (label, key_a, key_b) whose cells share a step count and seeds there: W1 and
    return at `at` (or the largest step count both reached; see at_common_step) over the seeds both
    have, with the verdict of a against b."""
    out = []
    for label, ka, kb in comparisons:
        both = at_common_step(by, [ka, kb], at)
        if not both:
            continue
        a, b = both
        seeds = sorted(set(a["seeds"]) & set(b["seeds"]))  # paired: the seeds both have there
        if not seeds:
            continue
        w = [[c["seeds"][s]["w1"] for s in seeds] for c in (a, b)]
        r = [[c["seeds"][s]["normalized_mean"] for s in seeds] for c in (a, b)]
        v = f"W1 {_beats(*w, True)}; return {_beats(*r, False)}"
        out.append(
            f"| {label} ({steps_text(a['steps'])} steps, seeds {', '.join(map(str, seeds))}) | "
            f"{ms(w[0])} / {ms(w[1])} | {ms(r[0], 1)} / {ms(r[1], 1)} | {v} |"
        )
    return out


def ce_pairs():
    """(label, CE cell key, baseline cell key) for each CE kind against its baseline, in every env
    and level, in the reference's `cdt` mode: the comparisons the tables below make."""
    return [
        (f"{env}-{lv} {ce} vs {base}", (ce, env, lv, "cdt"), (base, env, lv, "cdt"))
        for ce, base in PAIRS
        for env in ENVS
        for lv in LEVELS
    ]


def verdicts(lines, at=None):
    """Cell by cell: does the CE kind beat its baseline on W1 and on return, by more than the
    spread, at `at` (or the largest step count both reached)? And the hist-mode ablation likewise."""
    by = by_cell(lines)
    cells = ce_pairs()
    out = ["### CE against its baseline, cell by cell", ""]
    out.append("| cell | W1 CE / base | return CE / base | verdict |")
    out.append("|---|---|---|---|")
    out += _compare_rows(by, cells, at)
    ablation = [
        (f"{env}-{lv} {ce}: normalized vs cdt", (ce, env, lv, "normalized"), (ce, env, lv, "cdt"))
        for ce, _ in PAIRS
        for env in ENVS
        for lv in LEVELS
    ]
    rows = _compare_rows(by, ablation, at)
    if rows:
        out += ["", "### Ablation: the histogram mode", ""]
        out.append(
            "`--hist-mode normalized` (each row a distribution summing to 1) against the reference's `cdt` "
            "(raw counts still to come), the same kind, level and seeds."
        )
        out.append("")
        out.append("| cell | W1 normalized / cdt | return normalized / cdt | verdict |")
        out.append("|---|---|---|---|")
        out += rows
    out.append("")
    return out


def protocol_table(lines, at=None):
    """The protocol ablation: each cell trained with its targets left in training (`+kept`) beside
    the same cell with CDT's held-out targets, at `at` over the seeds both have: W1, return and
    each seed's mean episode length, and the verdict of kept against held out."""
    by = by_cell(lines)
    rows = []
    for kind, env, lv, m in sorted(k for k in by if k[3].endswith("+kept")):
        ka, kb = (kind, env, lv, m), (kind, env, lv, m.removesuffix("+kept"))
        both = at_common_step(by, [ka, kb], at)
        if not both:
            continue
        a, b = both
        seeds = sorted(set(a["seeds"]) & set(b["seeds"]))
        if not seeds:
            continue
        w = [[c["seeds"][s]["w1"] for s in seeds] for c in (a, b)]
        r = [[c["seeds"][s]["normalized_mean"] for s in seeds] for c in (a, b)]
        lens = [", ".join(f"{c['seeds'][s]['length_mean']:.0f}" for s in seeds) for c in (a, b)]
        rows.append(
            f"| {env}-{lv} {kind} ({steps_text(a['steps'])}, seeds {', '.join(map(str, seeds))}) | "
            f"{ms(w[0])} / {ms(w[1])} | {ms(r[0], 1)} / {ms(r[1], 1)} | {lens[0]} / {lens[1]} | "
            f"W1 {_beats(*w, True)}; return {_beats(*r, False)} |"
        )
    if not rows:
        return []
    out = ["### The protocol question: targets held out of training, or left in", ""]
    out.append(
        "The paper says only that it takes each dataset's best trajectory as the target. CDT's code, which "
        "`train` follows, holds the 5 best and 5 median episodes out of training; `--keep-targets` trains on "
        "them too and evaluates against the same targets. Kept / held out, paired seeds; the episode "
        "lengths are each seed's mean over its evaluation episodes (the target's is in *Every held-out "
        "target*)."
    )
    out.append("")
    out.append("| cell | W1 kept / held out | return kept / held out | episode length kept / held out | verdict |")
    out.append("|---|---|---|---|---|")
    return out + rows + [""]


def step_table(lines):
    """CE against its baseline at every step count both were evaluated at: mean ± std over the
    seeds that reached it (n of each), best target. The tables above are read at one step count;
    this shows whether the seeds agree along the way and where the curves flatten."""
    by = by_cell(lines)
    rows = []
    for label, ka, kb in ce_pairs():
        if ka not in by or kb not in by:
            continue
        steps = sorted({s for v in by[ka].values() for s in v} & {s for v in by[kb].values() for s in v})
        for st in steps:
            a = [v[st] for v in by[ka].values() if st in v]
            b = [v[st] for v in by[kb].values() if st in v]
            w = [[ln["w1"] for ln in x] for x in (a, b)]
            r = [[ln["normalized_mean"] for ln in x] for x in (a, b)]
            rows.append(
                f"| {label} | {steps_text(st)} | {len(a)} / {len(b)} | "
                f"{ms(w[0])} / {ms(w[1])} | {ms(r[0], 1)} / {ms(r[1], 1)} |"
            )
    if not rows:
        return []
    out = ["### CE against its baseline at every step count", ""]
    out.append(
        "Mean ± std over the seeds evaluated at that step (seeds CE / base), best target: the cells above "
        "are read at one step count, this follows the seeds along the curves."
    )
    out.append("")
    out.append("| cell | steps | seeds | W1 CE / base | return CE / base |")
    out.append("|---|---|---|---|---|")
    return out + rows + [""]


def targets_table(lines):
    """CDT's protocol, every held-out target: for each CE/baseline pair whose trials both finished
    (all targets evaluated at the same final step), W1 and return per target, mean ± std over the
    seeds that have it, and on how many targets CE's mean W1 is lower."""
    full = defaultdict(dict)  # (cell key, seed, steps) -> target_index -> line
    for ln in lines:
        key = (ln["kind"], ln["env"], ln["level"], mode(ln))
        full[(key, ln["seed"], ln["steps"])][ln["target_index"]] = ln
    out = []
    for _, ka, kb in ce_pairs():
        (ce, env, lv, _), base = ka, kb[0]
        # (seed, steps) pairs where both kinds have every target
        done = {
            (seed, st)
            for (k, seed, st), t in full.items()
            if k == ka and len(t) > 1 and len(full.get((kb, seed, st), {})) == len(t)
        }
        if not done:
            continue
        st = max(s for _, s in done)
        seeds = sorted(seed for seed, s in done if s == st)
        a = [full[(ka, seed, st)] for seed in seeds]
        b = [full[(kb, seed, st)] for seed in seeds]
        out += [f"**{env}-{lv}, {ce} vs {base}** ({steps_text(st)} steps, seeds {', '.join(map(str, seeds))})", ""]
        out.append("| target | steps | return | W1 CE / base | return CE / base |")
        out.append("|---|---|---|---|---|")
        wins = 0
        for i in sorted(a[0]):
            t = a[0][i]
            w = [[x[i]["w1"] for x in y] for y in (a, b)]
            r = [[x[i]["normalized_mean"] for x in y] for y in (a, b)]
            wins += statistics.fmean(w[0]) < statistics.fmean(w[1])
            name = t["target"].split(" (")[0]
            rank = t["target"].split(" (")[1].split(",")[0] if " (" in t["target"] else ""
            out.append(
                f"| {name} ({rank}) | {t['target_length']} | {t['target_return']:.0f} | "
                f"{ms(w[0])} / {ms(w[1])} | {ms(r[0], 1)} / {ms(r[1], 1)} |"
            )
        mean_w = [statistics.fmean(x[i]["w1"] for x in y for i in x) for y in (a, b)]
        out += [
            "",
            f"W1 averaged over the {len(a[0])} targets: {mean_w[0]:.2f} for {ce}, {mean_w[1]:.2f} for {base}; "
            f"{ce} is closer on {wins} of {len(a[0])}.",
            "",
        ]
    if not out:
        return []
    return ["### Every held-out target (CDT's protocol)", "", *out]


def eace_table(lines):
    """EACE beside the mean action error, at each trial's last evaluated step (best target)."""
    out = ["### EACE and the mean action error", ""]
    out.append(
        "EACE rewards a policy that is wrong with low confidence: an untrained policy scores well. "
        "The mean action error (teacher-forced over the held-out episodes) is printed beside it so that "
        "a low EACE from a poor policy can be told apart.",
    )
    out.append("")
    out.append("| trial | steps | EACE | mean action error |")
    out.append("|---|---|---|---|")
    last = {}
    for ln in lines:
        if "eace" in ln and (ln["trial"] not in last or ln["steps"] > last[ln["trial"]]["steps"]):
            last[ln["trial"]] = ln
    for t, ln in sorted(last.items()):
        out.append(f"| {t} | {ln['steps']} | {ln['eace']:.3f} | {ln['mean_action_error']:.3f} |")
    out.append("")
    return out


def recipe_line(lines):
    """What the result lines say they were trained and evaluated with: the paper's recipe (tables
    4-6, `train.recipe`) or each way they depart from it, and the evaluation episodes per target."""
    from .train import recipe

    # the steps are in every table; keep_targets is the protocol ablation's own section
    paper_recipe = {k: v for k, v in recipe("dt").items() if k not in ("steps", "keep_targets")}
    departs = defaultdict(set)  # key -> the values the lines have where they differ from the paper's
    for ln in lines:
        for k, v in ln.get("recipe", {}).items():
            if k in paper_recipe and v != paper_recipe[k]:
                departs[k].add(v)
    eps = sorted({ln["episodes"] for ln in lines if "episodes" in ln})
    if departs:
        what = "; ".join(
            f"{k} {', '.join(map(str, sorted(v, key=str)))} (paper {paper_recipe[k]})"
            for k, v in sorted(departs.items())
        )
        recipe_text = f"the paper's (tables 4-6, `train.recipe`) but where the lines say otherwise: {what}"
    else:
        recipe_text = "the paper's (tables 4-6, `train.recipe`)"
    if eps:
        seeds = (
            "reset seed 0" if eps == [1] else f"reset seeds 0-{eps[0] - 1}" if len(eps) == 1 else "reset seeds from 0"
        )
        episodes = f"{' or '.join(map(str, eps))} evaluation episode{'s' if eps[-1] > 1 else ''} per target ({seeds})"
    else:
        episodes = "evaluation episodes not recorded"
    return f"- Recipe: {recipe_text}; {episodes}; the target of the tables is the best held-out episode (`heldout:0`)."


def read_at(at):
    """The sentence that says at which step count the tables are read."""
    if at is None:
        return ["Ours: mean ± std over seeds at the step count given: the largest that every seed of the cell reached."]
    return [
        f"Ours: mean ± std over the seeds evaluated at {steps_text(at)} steps (`report --at {at}`, where the "
        "learning curves have flattened: see *Have the curves flattened* below); a cell that no seed has "
        "taken that far is given at the largest step every seed of it reached, said in its steps column. "
        "The recipe's 100k is in *CE against its baseline at every step count*."
    ]


def curve_table(cs):
    out = ["| trial | " + "steps: normalised return / W1 to the best target |", "|---|---|"]
    for (env, level, kind, mode, seed), pts in sorted(cs.items()):
        cells = "; ".join(f"{steps_text(s)}: {n:.1f} / {w:.2f}" for s, n, w in pts)
        out.append(f"| {env}-{level} {kind}{mode_words(mode)} s{seed} | {cells} |")
    out.append("")
    return out


def write_report(results="study/results", out="docs/results.md", figures="docs/figures", at=None):
    """The document; `at`: the step count the tables are read at (where the curves flatten; each
    cell that has not reached it at its largest step every seed reached)."""
    lines = load(results)
    if not lines:
        body = ["# Results", "", f"No study results in {results} yet: run `make study`.", ""]
        write_text(out, "\n".join(body))
        return out
    cells = final_cells(lines, at)
    cs = curves(lines)
    Path(figures).mkdir(parents=True, exist_ok=True)
    curve_svg = Path(figures) / "learning-curves.svg"
    plot_curves(cs, curve_svg)
    commits = sorted({ln["commit"] for ln in lines})
    cpus = sorted({ln["cpu"] for ln in lines})
    gens = sorted({f"{ln['dataset']} ({ln['generator']})" for ln in lines})
    rel = (
        Path(curve_svg).relative_to(Path(out).parent) if Path(curve_svg).is_relative_to(Path(out).parent) else curve_svg
    )
    body = [
        "# Results: the paper's claim on our own policies",
        "",
        "Written by `make study-report` (`python -m cedm_export report`) from `study/results/*.jsonl`; "
        "the trials come from `python -m cedm_export sweep --grid study/grid.toml` (`make study`). "
        "Every number below is computed from those files. Our datasets are generated by `cedm datagen` "
        "(docs/datasets.md), the paper's are D4RL's: compare the direction and size of each effect, not "
        "equal figures.",
        "",
        f"- Result lines: {len(lines)} from {len({ln['trial'] for ln in lines})} trials; commits {', '.join(commits)}.",
        f"- CPUs: {'; '.join(cpus)}.",
        f"- Datasets: {'; '.join(gens)}.",
        recipe_line(lines),
        "",
        "## Learning curves",
        "",
        f"![learning curves]({rel})",
        "",
        *curve_table(cs),
        "## Tables 1-3 and 7-15, ours beside the paper's",
        "",
        *read_at(at),
        "Paper: mean ± std over 5 seeds of D4RL data. Return is D4RL-normalised; "
        f"{paper.NOTE}. Two of the paper's printed Averages disagree with its own cells (Table 1's CEDT "
        "Hopper return: cells average 66.95, printed 70.96, as CEDC's; Table 14's CEDC HalfCheetah TV: "
        "0.14, printed 0.12); its Totals add the printed Averages, and so does the row *all 9 cells*. "
        "Our Walker2d and HalfCheetah datasets are generated as Hopper's are (docs/datasets.md, *The levels "
        "the paper's tables train on*): every medium-replay level is an ARS policy's perturbation rollouts, "
        "not a SAC replay buffer, so it is the level least like D4RL's (docs/ce-fall.md section 3), and "
        "linear ARS reaches half of SAC's HalfCheetah expert, so every HalfCheetah level sits far below "
        "D4RL's (medium 23.8 normalised against about 42).",
        "",
        *paper_tables(cells),
        *protocol_table(lines, at),
        *verdicts(lines, at),
        *(flat_table(lines, at) if at else []),
        *step_table(lines),
        *targets_table(lines),
        *eace_table(lines),
        *figure2_section(cells, figures, Path(out).parent),
    ]
    write_text(out, "\n".join(body))
    return out
