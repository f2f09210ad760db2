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

from .files import write_text

LEVELS = ("medium", "medium-expert", "medium-replay")
SHORT = {"medium": "Med", "medium-expert": "Med-Exp", "medium-replay": "Med-Rep"}
ENVS = ("halfcheetah", "hopper", "walker2d")
PAIRS = (("cedt", "dt"), ("cedc", "dc"), ("cedmamba", "dmamba"))

# The paper's Hopper rows (tables 1, 2, 3, 10-15): metric -> kind -> (Med, Med-Exp, Med-Rep),
# each (mean, std); None where the paper's table does not give it.
PAPER = {
    "w1": {
        "cedt": ((0.14, 0.02), (0.13, 0.03), (0.26, 0.18)),
        "dt": ((0.14, 0.02), (0.13, 0.03), (0.70, 0.18)),
        "cedc": ((0.13, 0.02), (0.12, 0.04), (0.28, 0.19)),
        "dc": ((0.15, 0.03), (0.15, 0.07), (0.93, 0.33)),
        "cedmamba": ((0.15, 0.03), (0.10, 0.02), (0.39, 0.23)),
        "dmamba": ((0.14, 0.03), (0.15, 0.02), (0.65, 0.18)),
    },
    "normalized_mean": {
        "cedt": ((59.85, 0.52), (78.88, 16.25), (62.11, 17.96)),
        "dt": ((57.80, 2.41), (90.16, 11.58), (20.34, 5.51)),
        "cedc": ((62.67, 1.62), (75.06, 8.86), (75.14, 13.39)),
        "dc": ((59.13, 3.28), (76.57, 19.08), (30.84, 24.95)),
    },
    "kl": {
        "cedt": ((0.10, 0.02), (0.10, 0.03), (0.40, 0.38)),
        "dt": ((0.14, 0.02), (0.15, 0.08), (0.88, 0.41)),
        "cedc": ((0.11, 0.03), (0.08, 0.03), (0.38, 0.36)),
        "dc": ((0.17, 0.02), (0.12, 0.05), (0.89, 0.26)),
        "cedmamba": ((0.10, 0.03), (0.06, 0.01), (0.82, 0.69)),
        "dmamba": ((0.11, 0.03), (0.19, 0.07), (0.95, 0.40)),
    },
    "tv": {
        "cedt": ((0.18, 0.02), (0.15, 0.03), (0.31, 0.14)),
        "dt": ((0.19, 0.03), (0.19, 0.07), (0.53, 0.13)),
        "cedc": ((0.17, 0.03), (0.15, 0.03), (0.31, 0.14)),
        "dc": ((0.22, 0.02), (0.17, 0.04), (0.51, 0.09)),
        "cedmamba": ((0.17, 0.02), (0.12, 0.01), (0.47, 0.18)),
        "dmamba": ((0.18, 0.03), (0.21, 0.04), (0.54, 0.12)),
    },
}
PAPER_RETURN_NOTE = "the paper's table 3 prints no DMamba/CEDMamba returns for Hopper (its return half is missing)"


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


def by_cell(lines):
    """(kind, env, level, hist_mode) -> {seed: {steps: line}}, best target (heldout:0)."""
    by = defaultdict(lambda: defaultdict(dict))
    for ln in lines:
        if ln["target_index"] == 0:
            by[(ln["kind"], ln["env"], ln["level"], ln["hist_mode"])][ln["seed"]][ln["steps"]] = ln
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
        rows.append(
            f"| {env}-{lv} {kind} | {ms(r0, 1)} / {ms(w0)} ({len(seeds)}) | {later[0] // 1000}k-{later[-1] // 1000}k "
            f"({len(later)}) | {max(dr):+.1f} / {statistics.fmean(dr):+.1f} | {min(dw):+.2f} / "
            f"{statistics.fmean(dw):+.2f} | {above} |"
        )
    if not rows:
        return []
    out = [f"### Have the curves flattened by {at // 1000}k?", ""]
    out.append(
        f"Each cell at {at // 1000}k (mean ± std over its seeds there, n), and the change from there at every later "
        "step it was evaluated at, seed by seed (each step the mean change over the seeds that reached it): the "
        f"best and the mean change, and how many later steps return more than at {at // 1000}k by more than the "
        f"seeds' std there. {later_better} of {len(rows)} cells have such a step."
    )
    out.append("")
    out.append(
        f"| cell | at {at // 1000}k: return / W1 (n) | later steps (n) | return change: best / mean | "
        "W1 change: best / mean | later steps above |"
    )
    out.append("|---|---|---|---|---|---|")
    return out + rows + [""]


def curves(lines):
    """(env, level, kind, hist_mode, seed) -> [(steps, normalised, w1)] on the best target."""
    out = defaultdict(list)
    for ln in lines:
        if ln["target_index"] == 0:
            out[(ln["env"], ln["level"], ln["kind"], ln["hist_mode"], ln["seed"])].append(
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
            label = f"{kind}{' (normalized)' if mode == 'normalized' else ''} seed {seed}"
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
    fig.suptitle(f"{ln['trial']} at {ln['steps'] // 1000}k steps, in {ln['env']}", fontsize=11)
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
            missing.append(f"{ln['trial']} at {c['steps'] // 1000}k")
            continue
        name = f"figure2-{ln['trial']}-{c['steps'] // 1000}k.svg"
        plot_figure2(ln, Path(figures) / name)
        rel = os.path.relpath(Path(figures) / name, doc_dir)
        out += [f"**{ln['trial']}** (seed {seed} of {len(c['seeds'])}, {c['steps'] // 1000}k steps)", ""]
        out += [f"![Figure 2, {ln['trial']}]({rel})", ""]
    if missing:
        out.append(
            "Not drawn, their result lines being older than the histograms they now keep (the trial's next "
            "evaluation brings it): " + ", ".join(missing) + "."
        )
        out.append("")
    return out


def paper(metric, kind, level):
    rows = PAPER.get(metric, {}).get(kind)
    if rows is None:
        return "—"
    m, s = rows[LEVELS.index(level)]
    return f"{m:.2f} ± {s:.2f}"


def table(cells, metric, title, pairs=PAIRS, digits=2, lower_better=True):
    """One of the paper's tables for `metric`, ours and the paper's per (kind, level) on Hopper,
    and the same for the other envs where we have cells (no paper column shown for them)."""
    out = [f"### {title}", ""]
    out.append("| env | kind | " + " | ".join(f"{SHORT[lv]} (ours)" for lv in LEVELS) + " | steps | paper (Hopper) |")
    out.append("|---|---|" + "---|" * (len(LEVELS) + 2))
    for ce, base in pairs:
        for env in ENVS:
            for kind in (ce, base):
                row = [cells.get((kind, env, lv, "cdt")) for lv in LEVELS]
                if not any(row):
                    continue
                vals = [ms([c["seeds"][s][metric] for s in c["seeds"]], digits) if c else "—" for c in row]
                steps = sorted({c["steps"] for c in row if c})
                ns = sorted({len(c["seeds"]) for c in row if c})
                plural = "s" if max(ns) > 1 else ""
                step_note = ", ".join(f"{s // 1000}k" for s in steps) + f" ({'/'.join(map(str, ns))} seed{plural})"
                p = " / ".join(paper(metric, kind, lv) for lv in LEVELS) if env == "hopper" else ""
                out.append(f"| {env} | {kind} | " + " | ".join(vals) + f" | {step_note} | {p} |")
    out.append("")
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
            f"| {label} ({a['steps'] // 1000}k steps, seeds {', '.join(map(str, seeds))}) | "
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
                f"| {label} | {st // 1000}k | {len(a)} / {len(b)} | "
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
        key = (ln["kind"], ln["env"], ln["level"], ln["hist_mode"])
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
        out += [f"**{env}-{lv}, {ce} vs {base}** ({st // 1000}k steps, seeds {', '.join(map(str, seeds))})", ""]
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


def read_at(at):
    """The sentence that says at which step count the tables are read."""
    if at is None:
        return ["Ours: mean ± std over seeds at the step count given: the largest that every seed of the cell reached."]
    return [
        f"Ours: mean ± std over the seeds evaluated at {at // 1000}k steps (`report --at {at}`, where the "
        "learning curves have flattened: see *Have the curves flattened* below); a cell that no seed has "
        "taken that far is given at the largest step every seed of it reached, said in its steps column. "
        "The recipe's 100k is in *CE against its baseline at every step count*."
    ]


def curve_table(cs):
    out = ["| trial | " + "steps: normalised return / W1 to the best target |", "|---|---|"]
    for (env, level, kind, mode, seed), pts in sorted(cs.items()):
        cells = "; ".join(f"{s // 1000}k: {n:.1f} / {w:.2f}" for s, n, w in pts)
        out.append(f"| {env}-{level} {kind}{' normalized' if mode == 'normalized' else ''} s{seed} | {cells} |")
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
        "- Recipe: the paper's (tables 4-6, `train.recipe`); 20 evaluation episodes per target (reset seeds "
        "0-19); the target of the tables is the best held-out episode (`heldout:0`).",
        "",
        "## Learning curves",
        "",
        f"![learning curves]({rel})",
        "",
        *curve_table(cs),
        "## Tables 1-3 (Hopper), ours beside the paper's",
        "",
        *read_at(at),
        "Paper: mean ± std over 5 seeds, in the order Med / Med-Exp / Med-Rep. "
        f"Return is D4RL-normalised; {PAPER_RETURN_NOTE}.",
        "",
        *table(cells, "w1", "W1 to the best target (lower is better)"),
        *table(cells, "normalized_mean", "Normalised return (higher is better)", digits=1),
        *table(cells, "kl", "KL(rollout || target)"),
        *table(cells, "tv", "TV"),
        *verdicts(lines, at),
        *(flat_table(lines, at) if at else []),
        *step_table(lines),
        *targets_table(lines),
        *eace_table(lines),
        *figure2_section(cells, figures, Path(out).parent),
    ]
    write_text(out, "\n".join(body))
    return out
