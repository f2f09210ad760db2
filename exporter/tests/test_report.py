"""report.py's comparisons: CE against its baseline, and the hist-mode ablation, at the largest
step count both cells reached (a CE trial at 30k is never set against a baseline at 40k)."""

import statistics

import pytest
from cedm_export import paper
from cedm_export.report import (
    curve_table,
    curves,
    final_cells,
    flat_table,
    paper_table,
    protocol_table,
    step_table,
    steps_text,
    targets_table,
    verdicts,
)


def line(kind, steps, w1, ret, mode="cdt", seed=0, target=0, env="hopper", level="medium-replay", **extra):
    return dict(
        kind=kind, env=env, level=level, hist_mode=mode, seed=seed, steps=steps,
        target_index=target, w1=w1, normalized_mean=ret, **extra,
    )  # fmt: skip


def test_ce_and_baseline_are_compared_at_the_largest_step_both_reached():
    lines = [
        line("dt", 10_000, 0.5, 17.0),
        line("dt", 20_000, 0.4, 30.0),
        line("dt", 30_000, 1.1, 6.0),  # the baseline one segment ahead
        line("cedt", 10_000, 0.6, 14.0),
        line("cedt", 20_000, 0.3, 20.0),
        line("cedt", 20_000, 0.9, 90.0, target=3),  # another target: not the tables'
    ]
    text = "\n".join(verdicts(lines))
    row = "hopper-medium-replay cedt vs dt (20k steps, seeds 0) | 0.30 ± 0.00 / 0.40 ± 0.00 | 20.0 ± 0.0 / 30.0 ± 0.0"
    assert row in text
    assert "W1 better (one seed: spread unknown); return worse" in text
    # the tables keep each cell's own last step
    assert final_cells(lines)[("dt", "hopper", "medium-replay", "cdt")]["steps"] == 30_000


def test_the_hist_mode_ablation_has_its_own_rows_and_spreads_over_seeds():
    lines = []
    for seed, (wn, wc) in enumerate([(0.20, 0.40), (0.22, 0.42), (0.24, 0.44)]):
        lines += [line("cedt", 10_000, wn, 30.0, "normalized", seed), line("cedt", 10_000, wc, 20.0, "cdt", seed)]
    text = "\n".join(verdicts(lines))
    assert "### Ablation: the histogram mode" in text
    row = "cedt: normalized vs cdt (10k steps, seeds 0, 1, 2) | 0.22 ± 0.02 / 0.42 ± 0.02 | 30.0 ± 0.0 / 20.0 ± 0.0"
    assert row in text
    assert "W1 better; return better" in text
    # no baseline: no CE-vs-baseline row
    assert "cedt vs dt" not in text


def test_cells_without_a_common_step_are_left_out():
    lines = [line("dt", 10_000, 0.5, 17.0), line("cedt", 20_000, 0.3, 20.0)]
    assert "cedt vs dt (" not in "\n".join(verdicts(lines))


def test_figure_2_is_drawn_for_each_cells_best_seed_from_its_result_line(tmp_path):
    """The best seed by return at the cell's step, from the histograms its line keeps; a cell whose
    line is older than them is named, not drawn."""
    from cedm_export.report import figure2_section

    def full(seed, ret, hist=True):
        ln = line("cedt", 20_000, 0.3, ret, seed=seed)
        ln.update(trial=f"hopper-medium-replay-cedt-s{seed}", episodes=2, target="heldout:0", kl=0.5, tv=0.2,
                  normalized_std=1.0, target_return=3000.0, env="hopper")  # fmt: skip
        if hist:
            ln["histogram"] = dict(feature_index=5, edges=[0.0, 1.0, 2.0], rollout=[0.7, 0.3], target=[0.4, 0.6])
            ln["episode_returns"] = [400.0, 420.0]
        return ln

    lines = [full(0, 14.0), full(1, 19.0), {**line("dt", 20_000, 0.5, 17.0), "trial": "hopper-medium-replay-dt-s0"}]
    figs, doc = tmp_path / "docs" / "figures", tmp_path / "docs"
    figs.mkdir(parents=True)
    (figs / "figure2-hopper-medium-replay-cedt-s1-10k.svg").write_text("an earlier step's")
    text = "\n".join(figure2_section(final_cells(lines), figs, doc))
    assert not (figs / "figure2-hopper-medium-replay-cedt-s1-10k.svg").exists()  # stale: removed
    assert "**hopper-medium-replay-cedt-s1** (seed 1 of 2, 20k steps)" in text
    assert "(figures/figure2-hopper-medium-replay-cedt-s1-20k.svg)" in text
    svg = (figs / "figure2-hopper-medium-replay-cedt-s1-20k.svg").read_text()
    assert "hopper-medium-replay-cedt-s1 at 20k steps" in svg and "W1 0.300" in svg
    assert not (figs / "figure2-hopper-medium-replay-cedt-s0-20k.svg").exists()  # not the best seed
    # the DT line keeps no histogram: named, not drawn
    assert "Not drawn" in text and "hopper-medium-replay-dt-s0 at 20k" in text.split("Not drawn")[1]


def test_the_step_table_follows_each_step_over_the_seeds_that_reached_it():
    """Seed 0 ahead of seed 1: at 10k both seeds, at 20k seed 0 alone, and a step only one kind
    reached is not a row."""
    lines = [
        line("dt", 10_000, 0.5, 17.0), line("dt", 10_000, 0.7, 19.0, seed=1), line("dt", 20_000, 0.4, 30.0),
        line("cedt", 10_000, 0.2, 14.0), line("cedt", 10_000, 0.4, 16.0, seed=1), line("cedt", 20_000, 0.3, 20.0),
        line("cedt", 30_000, 0.3, 21.0), line("cedt", 10_000, 9.0, 99.0, seed=1, target=4),
    ]  # fmt: skip
    text = "\n".join(step_table(lines))
    row = "| hopper-medium-replay cedt vs dt | "
    assert row + "10k | 2 / 2 | 0.30 ± 0.14 / 0.60 ± 0.14 | 15.0 ± 1.4 / 18.0 ± 1.4 |" in text
    assert row + "20k | 1 / 1 | 0.30 ± 0.00 / 0.40 ± 0.00 | 20.0 ± 0.0 / 30.0 ± 0.0 |" in text
    assert "| 30k |" not in text
    assert step_table([line("dt", 10_000, 0.5, 17.0)]) == []


def test_every_target_is_compared_once_both_trials_have_them_all():
    """Per target, CE against its baseline at the final step both evaluated every target at; the
    count of targets CE is closer on; nothing while one of them has the best target alone."""

    def at(kind, target, w1, ret, seed=0, steps=100_000):
        ln = line(kind, steps, w1, ret, seed=seed, target=target)
        ln.update(target=f"heldout:{target} (best {target}, episode {7 + target})", target_length=1000 - target,
                  target_return=3000.0 - target)  # fmt: skip
        return ln

    dt = [at("dt", i, 1.0, 15.0) for i in range(3)]
    cedt = [at("cedt", i, w, 11.0) for i, w in enumerate([0.5, 1.2, 0.9])]
    assert targets_table(dt + cedt[:1]) == []  # CE has the learning-curve line alone
    assert targets_table(dt[:1] + cedt[:1]) == []  # a segment's curve lines are not every target
    text = "\n".join(targets_table(dt + cedt + [at("cedt", 0, 0.1, 9.0, steps=90_000)]))
    assert "**hopper-medium-replay, cedt vs dt** (100k steps, seeds 0)" in text
    assert "| heldout:1 (best 1) | 999 | 2999 | 1.20 ± 0.00 / 1.00 ± 0.00 | 11.0 ± 0.0 / 15.0 ± 0.0 |" in text
    assert "W1 averaged over the 3 targets: 0.87 for cedt, 1.00 for dt; cedt is closer on 2 of 3." in text


def test_tables_are_read_at_the_given_step_over_the_seeds_that_reached_it():
    """`--at`: seed 0 ahead at 30k, seed 1 at 20k: read at 20k both seeds count; a cell that never
    reached it keeps its largest common step; the verdict pairs the seeds both kinds have there."""
    lines = [
        line("dt", 20_000, 0.4, 30.0), line("dt", 30_000, 1.1, 6.0), line("dt", 20_000, 0.6, 20.0, seed=1),
        line("cedt", 20_000, 0.3, 20.0), line("cedt", 20_000, 0.5, 24.0, seed=1),
        line("cedt", 20_000, 9.0, 9.0, seed=2),
        line("cedt", 10_000, 0.2, 11.0, "normalized"),
    ]  # fmt: skip
    cells = final_cells(lines, at=20_000)
    dt = cells[("dt", "hopper", "medium-replay", "cdt")]
    assert dt["steps"] == 20_000 and sorted(dt["seeds"]) == [0, 1]
    assert cells[("cedt", "hopper", "medium-replay", "normalized")]["steps"] == 10_000
    assert final_cells(lines)[("dt", "hopper", "medium-replay", "cdt")]["steps"] == 20_000  # seed 1 stops there
    assert final_cells(lines, at=30_000)[("dt", "hopper", "medium-replay", "cdt")]["seeds"].keys() == {0}
    text = "\n".join(verdicts(lines, at=20_000))
    # CEDT's seed 2 has no DT beside it: left out of the comparison
    assert "cedt vs dt (20k steps, seeds 0, 1) | 0.40 ± 0.14 / 0.50 ± 0.14 | 22.0 ± 2.8 / 25.0 ± 7.1" in text


def test_the_flattening_table_compares_later_steps_seed_by_seed():
    """Seed 0 and 1 at 30k (returns 10 and 14, std 2.83): at 40k seed 0 alone gains 3.0 (above the
    std), at 50k the two change by -1 and +3 (mean +1, under the std); CEDT with no later step has no row."""
    lines = [
        line("dt", 30_000, 0.5, 10.0), line("dt", 40_000, 0.4, 13.0), line("dt", 50_000, 0.6, 9.0),
        line("dt", 30_000, 0.7, 14.0, seed=1), line("dt", 50_000, 0.4, 17.0, seed=1),
        line("dt", 20_000, 0.1, 99.0, seed=2), line("cedt", 30_000, 0.3, 12.0),
    ]  # fmt: skip
    text = "\n".join(flat_table(lines, 30_000))
    row = "| hopper-medium-replay dt | 12.0 ± 2.8 / 0.60 ± 0.14 (2) | 40k-50k (2) | +3.0 / +2.0 | -0.10 / -0.10 | 1 |"
    assert row in text
    assert "1 of 1 cells have such a step" in text and "medium-replay cedt |" not in text
    assert flat_table(lines, 60_000) == []


# the two Averages the paper prints that its own cells do not give (see paper.NOTE in the report)
PAPER_SLIPS = {("normalized_mean", "cedt", "hopper"): 70.96, ("tv", "cedc", "halfcheetah"): 0.12}


@pytest.mark.parametrize("metric", sorted(paper.AVERAGE))
def test_the_papers_typed_cells_give_its_printed_averages_and_totals(metric):
    """A typing slip in paper.py shows here: each env's three cells average to the printed Average
    (to its rounding) but for the paper's own two slips, and the printed Averages sum to the Total."""
    for kind, envs in paper.AVERAGE[metric].items():
        for env, printed in envs.items():
            mean = statistics.fmean(m for m, _ in paper.CELLS[metric][kind][env])
            if (metric, kind, env) in PAPER_SLIPS:
                assert abs(mean - printed) > 0.01
                continue
            assert mean == pytest.approx(printed, abs=0.0051 + 1e-9), (kind, env)
        assert sum(envs.values()) == pytest.approx(paper.TOTAL[metric][kind], abs=0.011), kind


def test_a_partial_table_totals_ours_and_the_papers_over_the_same_cells():
    """Hopper Med-Rep for both kinds and Walker2d Med for CEDT alone: the Total is over the one cell
    both have (ours 0.30 / 0.50; the paper's 0.26 / 0.70 there), a cell of one kind is shown but not
    summed, and the paper's printed Total closes the table."""
    lines = [
        line("cedt", 30_000, 0.2, 50.0), line("cedt", 30_000, 0.4, 60.0, seed=1),
        line("dt", 30_000, 0.5, 20.0), line("dt", 30_000, 0.5, 22.0, seed=1),
        line("cedt", 30_000, 9.0, 1.0, env="walker2d", level="medium"),
    ]  # fmt: skip
    text = "\n".join(paper_table(final_cells(lines, 30_000), "w1", "cedt", "dt", "T"))
    assert "| Hp ours | — | — | 0.30 ± 0.14 | 0.30 | — | — | 0.50 ± 0.00 | 0.50 |" in text
    assert "| Wk ours | 9.00 ± 0.00 | — | — | — | — | — | — | — |" in text
    assert "| **Total, ours** (1 cell) | |  |  | **0.30** | |  |  | **0.50** |" in text
    assert "| Total, paper, same cells | |  |  | 0.26 | |  |  | 0.70 |" in text
    assert "| Total, paper, all 9 cells (as printed) | |  |  | 1.19 | |  |  | 1.39 |" in text
    assert "HC ours" not in text and "| HC paper | 0.19 ± 0.01 |" in text
    # Table 3's returns: the paper gives only Hopper-Medium-Replay's means, from its text
    mamba = [line("cedmamba", 30_000, 0.2, 50.0), line("dmamba", 30_000, 0.3, 40.0)]
    text = "\n".join(paper_table(final_cells(mamba, 30_000), "normalized_mean", "cedmamba", "dmamba", "T", 1))
    assert "| Total, paper, same cells | |  |  | 78.2 | |  |  | 41.0 |" in text
    assert "| Hp paper | — | — | 78.2 | 78.2 | — | — | 41.0 | 41.0 |" in text
    assert paper_table(final_cells(mamba, 30_000), "w1", "cedc", "dc", "T") == []


def test_the_protocol_ablation_is_its_own_cell_beside_the_held_out_one():
    """Lines trained with keep_targets are another cell (not mixed into the tables' held-out one),
    compared with it over paired seeds, with each seed's episode length."""
    kept = {"recipe": {"keep_targets": True}}
    lines = [
        line("dt", 30_000, 0.3, 40.0, length_mean=410.0, **kept), line("dt", 30_000, 0.5, 44.0, seed=1,
        length_mean=450.0, **kept), line("dt", 30_000, 0.9, 20.0, length_mean=200.0),
        line("dt", 30_000, 0.7, 22.0, seed=1, length_mean=220.0), line("dt", 30_000, 0.1, 90.0, seed=2, **kept),
    ]  # fmt: skip
    cells = final_cells(lines, 30_000)
    assert sorted(cells[("dt", "hopper", "medium-replay", "cdt")]["seeds"]) == [0, 1]
    assert cells[("dt", "hopper", "medium-replay", "cdt")]["seeds"][0]["w1"] == 0.9
    text = "\n".join(protocol_table(lines, 30_000))
    row = (
        "| hopper-medium-replay dt (30k, seeds 0, 1) | 0.40 ± 0.14 / 0.80 ± 0.14 | 42.0 ± 2.8 / 21.0 ± 1.4 | "
        "410, 450 / 200, 220 | W1 better; return better |"
    )
    assert row in text
    assert protocol_table(lines[2:4], 30_000) == []
    # each trial's learning-curve row says which variant it is (a kept trial once printed as the
    # held-out one of the same seed)
    rows = curve_table(curves(lines))
    assert "| hopper-medium-replay dt kept s0 | 30k: 40.0 / 0.30 |" in rows
    assert "| hopper-medium-replay dt s0 | 30k: 20.0 / 0.90 |" in rows


def test_steps_below_a_thousand_print_as_steps():
    got = [steps_text(s) for s in (2, 1, 999, 1000, 30_000, 2500)]
    assert got == ["2 steps", "1 step", "999 steps", "1k", "30k", "2.5k"]


def test_the_recipe_line_says_what_the_result_lines_were_trained_with():
    """The tiny grid's lines (hidden 16, 1 layer, batch 4, 1 episode) are not called the paper's
    recipe with 20 episodes; the paper's lines are."""
    from cedm_export.report import recipe_line
    from cedm_export.train import recipe

    paper_ln = {"recipe": {**recipe("dt"), "steps": 30_000, "hist_mode": "cdt"}, "episodes": 20}
    tiny = {"recipe": {**recipe("dt"), "hidden": 16, "layers": 1, "batch_size": 4, "steps": 4}, "episodes": 1}
    assert recipe_line([paper_ln]) == (
        "- Recipe: the paper's (tables 4-6, `train.recipe`); 20 evaluation episodes per target (reset seeds "
        "0-19); the target of the tables is the best held-out episode (`heldout:0`)."
    )
    text = recipe_line([tiny])
    assert "batch_size 4 (paper 64); hidden 16 (paper 128); layers 1 (paper 3)" in text
    assert "1 evaluation episode per target (reset seed 0)" in text and "20 evaluation" not in text
