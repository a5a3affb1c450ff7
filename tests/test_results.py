"""Tests of memnav_rl.evaluation.results: per-map-type tables, per-length aggregates, writers."""

import math
import warnings

import numpy as np
import pytest
from reference import exact_bootstrap_interval

from memnav_rl.evaluation.confidence import bootstrap_interval, wilson_interval
from memnav_rl.evaluation.results import (
    EPISODE_FIELDS,
    EvalResult,
    comparison_markdown,
    write_rows_csv,
)


def _row(kind, length, success, steps, agree, expert_steps=10):
    return dict(
        index=0,
        kind=kind,
        length=length,
        orientation=0,
        width=1,
        success=success,
        collision=not success,
        truncated=False,
        steps=steps,
        expert_steps=expert_steps,
        expert_success=True,
        agree_steps=agree,
        class_accuracy=agree / steps,
        astar_ratio=steps / expert_steps if success else math.nan,
    )


SYNTHETIC = [
    _row("cul_de_sac", 20, True, 10, 10),
    _row("cul_de_sac", 20, False, 4, 1),
    _row("cul_de_sac", 30, True, 15, 12),
    _row("parallel_walls", 20, True, 8, 8, expert_steps=8),
    _row("parallel_walls", 30, False, 20, 5),
]


def test_table_aggregates_per_map_type():
    rows = EvalResult(SYNTHETIC, max_steps=500).table()
    assert [r["kind"] for r in rows] == ["parallel_walls", "cul_de_sac"]
    pw, cds = rows
    assert (cds["episodes"], cds["successes"]) == (3, 2)
    assert cds["success_pct"] == pytest.approx(200 / 3)
    lo, hi = wilson_interval(2, 3)
    assert cds["success_pct_ci"] == pytest.approx((100 * lo, 100 * hi))
    # Mean of per-episode accuracies (1.0, 0.25, 0.8) and of successful ratios (1.0, 1.5).
    assert cds["class_acc_pct"] == pytest.approx(100 * (1.0 + 0.25 + 0.8) / 3)
    assert cds["astar_ratio"] == pytest.approx(1.25)
    assert cds["class_acc_pct_ci"][0] <= cds["class_acc_pct"] <= cds["class_acc_pct_ci"][1]
    assert pw["astar_ratio"] == 1.0 and pw["success_pct"] == 50.0
    # Step-pooled accuracy: (10 + 1 + 12) / (10 + 4 + 15).
    pooled = EvalResult(SYNTHETIC, max_steps=500).table(accuracy="step")[1]
    assert pooled["class_acc_pct"] == pytest.approx(100 * 23 / 29)


@pytest.mark.parametrize("accuracy", ["episode", "step"])
def test_accuracy_interval_is_the_exact_bootstrap_of_episodes_or_of_pooled_steps(accuracy):
    # Cul-de-sac: accuracies (1.0, 0.25, 0.8) over (10, 4, 15) steps; all 27 resamples of
    # the three episodes enumerated (tests/reference.py). Pooling the steps weighs the
    # 4-step episode less: the lower end rises from 0.5 to 2/3.
    row = EvalResult(SYNTHETIC, max_steps=500).table(0.6, accuracy, n_resamples=20000)[1]
    weights = None if accuracy == "episode" else [10, 4, 15]
    lo, hi = exact_bootstrap_interval([1.0, 0.25, 0.8], weights, 0.6)
    assert row["class_acc_pct_ci"] == pytest.approx((100 * lo, 100 * hi), abs=1e-9)
    assert (lo, hi) == pytest.approx((0.5, 13 / 15) if weights is None else (2 / 3, 0.875))
    assert row["success_pct_ci"] == pytest.approx(tuple(100 * x for x in wilson_interval(2, 3, 0.6)))
    # The A* ratio over the successful episodes (1.0, 1.5): both ends are atoms of the
    # resample means 1.0, 1.25, 1.5 (probabilities 1/4, 1/2, 1/4).
    assert row["astar_ratio_ci"] == pytest.approx((1.0, 1.5))


def test_by_length_for_fig5():
    res = EvalResult(SYNTHETIC, max_steps=500)
    allk = res.by_length()
    assert [r["length"] for r in allk] == [20, 30]
    assert allk[0]["episodes"] == 3
    assert allk[0]["class_acc_pct"] == pytest.approx(100 * (1.0 + 0.25 + 1.0) / 3)
    assert allk[0]["astar_ratio"] == pytest.approx(1.0)
    cds = res.by_length("cul_de_sac")
    assert cds[1]["astar_ratio"] == pytest.approx(1.5) and cds[1]["success_pct"] == 100.0
    with warnings.catch_warnings():  # no ratio at all: NaN, without a mean of nothing
        warnings.simplefilter("error")
        assert math.isnan(res.by_length("parallel_walls")[1]["astar_ratio"])
    with pytest.raises(ValueError, match="kind"):
        res.by_length("corridor")


def test_csv_round_trip_and_markdown(tmp_path):
    res = EvalResult(SYNTHETIC, max_steps=500, label="dnc")
    path = res.to_csv(tmp_path / "ep.csv", extra={"test_set": "extrap"})
    header = path.read_text().splitlines()[0].split(",")
    assert header == ["test_set", "label", *EPISODE_FIELDS]
    back = EvalResult.from_csv(path, max_steps=500)
    for a, b in zip(back.episodes, SYNTHETIC):
        for k in EPISODE_FIELDS:
            assert a[k] == b[k] or (math.isnan(a[k]) and math.isnan(b[k])), k
    md = res.to_markdown()
    assert "| Cul-de-sac | 3 | 66.7 [" in md and "| 1.250 [" in md


def test_table_defaults_and_float32_accuracies():
    # twelve episodes of distinct accuracies: the reported intervals use 2000 resamples
    # from seed 0, and float32 accuracies are averaged in float64
    rng = np.random.default_rng(4)
    rows = [dict(_row("cul_de_sac", 20, True, 10, 5), class_accuracy=float(a), astar_ratio=1 + float(r))
            for a, r in zip(rng.random(12), rng.random(12))]
    res = EvalResult(rows, max_steps=500)
    assert res.table() == res.table(0.95, "episode", 2000, 0)
    # the seed is that of both bootstraps, accuracy's and the A* ratio's
    ratios = [r["astar_ratio"] for r in rows]
    assert res.table(seed=1)[0]["astar_ratio_ci"] == bootstrap_interval(ratios, seed=1)
    assert res.table(seed=1)[0]["astar_ratio_ci"] != res.table(seed=0)[0]["astar_ratio_ci"]
    assert res.table()[0]["class_acc_pct_ci"] != res.table(seed=1)[0]["class_acc_pct_ci"]
    assert res.table()[0]["class_acc_pct_ci"] != res.table(n_resamples=2001)[0]["class_acc_pct_ci"]
    f32 = [dict(r, class_accuracy=np.float32(r["class_accuracy"])) for r in rows]
    f64 = [dict(r, class_accuracy=float(np.float32(r["class_accuracy"]))) for r in rows]
    assert EvalResult(f32, 500).table()[0]["class_acc_pct"] == EvalResult(f64, 500).table()[0]["class_acc_pct"]
    assert EvalResult(f32, 500).by_length() == EvalResult(f64, 500).by_length()


def test_by_length_names_the_kind_and_averages_success_over_the_group():
    res = EvalResult(SYNTHETIC, max_steps=500)
    # length 20: cul-de-sac success, failure, parallel walls success -> 2 of 3
    pooled = res.by_length()[0]
    assert (pooled["kind"], pooled["episodes"]) == ("all", 3)
    assert pooled["success_pct"] == pytest.approx(200 / 3)
    cds = res.by_length("cul_de_sac")[0]
    assert (cds["kind"], cds["episodes"], cds["success_pct"]) == ("cul_de_sac", 2, 50.0)


def test_markdown_follows_the_confidence_and_the_accuracy_asked_for():
    res = EvalResult(SYNTHETIC, max_steps=500)
    lines = res.to_markdown(confidence=0.9, accuracy="step").split("\n")
    assert lines[0].count("[90% CI]") == 3
    assert lines[1] == "|---|---|---|---|---|"
    assert len(lines) == 4
    row = res.table(0.9, "step")[1]
    lo, hi = row["success_pct_ci"]
    # step-pooled accuracy of the cul-de-sacs: 23 / 29 = 79.3 %
    assert lines[3].startswith(f"| Cul-de-sac | 3 | 66.7 [{lo:.1f}, {hi:.1f}] | 79.3 [")
    # the A* ratios 1.0 and 1.5 resample to means 1.0, 1.25, 1.5 (1/4, 1/2, 1/4): both ends
    assert lines[3].endswith("| 1.250 [1.000, 1.500] |")
    # no success and no step: the ratio and the accuracy are not available
    failed = dict(_row("cul_de_sac", 3, False, 1, 0), class_accuracy=math.nan)
    z2 = 1.959963984540054**2  # Wilson's upper end for 0 of 1: z² / (1 + z²) = 79.3 %
    assert f"{100 * z2 / (1 + z2):.1f}" == "79.3"
    assert EvalResult([failed], max_steps=200).to_markdown().split("\n")[2] == (
        "| Cul-de-sac | 1 | 0.0 [0.0, 79.3] | n/a | n/a |"
    )


def test_csv_keeps_label_max_steps_empty_cells_and_the_header_of_no_rows(tmp_path):
    res = EvalResult(SYNTHETIC[:1], max_steps=500, label="dnc")
    back = EvalResult.from_csv(res.to_csv(tmp_path / "one.csv"), max_steps=200, label="again")
    assert (back.max_steps, back.label) == (200, "again")
    assert back.episodes[0]["label"] == "dnc" and back.episodes[0]["steps"] == 10
    # rows without some fields (as by_length's docstring builds them): empty cells, read
    # back as empty strings, not as numbers or False
    minimal = [dict(kind="cul_de_sac", length=20, success=False, steps=9,
                    class_accuracy=0.5, astar_ratio=math.nan)]
    path = EvalResult(minimal, max_steps=500).to_csv(tmp_path / "minimal.csv")
    header, row = path.read_text().splitlines()
    cells = dict(zip(header.split(","), row.split(",")))
    assert cells["width"] == cells["expert_success"] == cells["index"] == ""
    e = EvalResult.from_csv(path, max_steps=500).episodes[0]
    assert (e["width"], e["expert_success"], e["agree_steps"]) == ("", "", "")
    assert (e["length"], e["success"], e["steps"]) == (20, False, 9)
    assert math.isnan(e["astar_ratio"])
    # a CSV of other columns (only the four required ones) reads back too
    write_rows_csv([dict(kind="parallel_walls", length=3, success=True, steps=8)],
                   tmp_path / "few.csv")
    few = EvalResult.from_csv(tmp_path / "few.csv", max_steps=200).episodes[0]
    assert few == dict(kind="parallel_walls", length=3, success=True, steps=8)
    # no episodes: the header alone
    empty = EvalResult([], max_steps=500).to_csv(tmp_path / "empty.csv", extra={"arch": "ff"})
    assert empty.read_text().splitlines() == [",".join(["arch", *EPISODE_FIELDS])]


def test_a_csv_without_the_episode_columns_is_refused_by_name(tmp_path):
    write_rows_csv([dict(kind="cul_de_sac", length=3, success=True)], tmp_path / "bad.csv")
    with pytest.raises(ValueError, match=r"lacks the episode columns \['steps'\]"):
        EvalResult.from_csv(tmp_path / "bad.csv", max_steps=200)


def test_comparison_puts_paper_numbers_beside_ours():
    res = EvalResult(SYNTHETIC, max_steps=500)
    md = comparison_markdown({"dnc": res, "expert": res, "lstm:run2": res}, "extrap")
    lines = md.splitlines()
    assert "(paper)" in lines[0]
    dnc_pw = next(line for line in lines if line.startswith("| DNC LSTM | Parallel Walls"))
    assert "| 56.5 |" in dnc_pw and "| 65.9 |" in dnc_pw and "| 1.781 |" in dnc_pw
    run2 = next(line for line in lines if line.startswith("| LSTM (run2) | Parallel Walls"))
    assert "| 1.660 |" in run2
    expert = next(line for line in lines if line.startswith("| expert | Cul-de-sac"))
    assert "—" in expert
    assert "(paper)" not in comparison_markdown({"dnc": res}).splitlines()[0]


def test_comparison_markdown_line_by_line():
    # one parallel-walls success of 8 steps, the expert's 8: 100 % [Wilson 1/1: 20.7, 100],
    # accuracy 100 % [100, 100], ratio 1.000 [1.000, 1.000]; the paper's figures beside
    from memnav_rl.evaluation.paper_tables import PAPER_RESULTS

    tiny = EvalResult([_row("parallel_walls", 3, True, 8, 8, expert_steps=8)], max_steps=200)
    ours = "100.0 [20.7, 100.0]", "100.0 [100.0, 100.0]", "1.000 [1.000, 1.000]"
    p = PAPER_RESULTS["interp"]["dnc"]["parallel_walls"]
    paper = f"{p['success_pct']:.1f}", f"{p['class_acc_pct']:.1f}", f"{p['astar_ratio']:.3f}"
    assert comparison_markdown({"dnc": tiny, "expert": tiny}, "interp").split("\n") == [
        "| Model | Map Type | Success % (ours) | Success % (paper) | Class. Acc % (ours, mean of episodes) "
        "| Class. Acc % (paper) | A* Ratio (ours) | A* Ratio (paper) |",
        "|---|---|---|---|---|---|---|---|",
        f"| DNC LSTM | Parallel Walls | {ours[0]} | {paper[0]} | {ours[1]} | {paper[1]} "
        f"| {ours[2]} | {paper[2]} |",
        f"| expert | Parallel Walls | {ours[0]} | — | {ours[1]} | — | {ours[2]} | — |",
    ]
    assert comparison_markdown({"ff": tiny}).split("\n") == [
        "| Model | Map Type | Success % | Class. Acc % (mean of episodes) | A* Ratio |",
        "|---|---|---|---|---|",
        f"| FF | Parallel Walls | {ours[0]} | {ours[1]} | {ours[2]} |",
    ]
    with pytest.raises(ValueError, match="test_set must be None or one of"):
        comparison_markdown({"ff": tiny}, "train")


def test_write_rows_csv_splits_named_intervals_into_nested_folders(tmp_path):
    path = tmp_path / "a" / "b" / "t.csv"
    rows = [{"a": 1, "ci": (0.5, 2.0), "b": "x"}]
    write_rows_csv(rows, path, fieldnames=["a", "ci", "absent"])
    assert path.read_text().splitlines() == ["a,ci_low,ci_high,absent", "1,0.5,2.0,"]


def test_write_rows_csv_splits_intervals(tmp_path):
    rows = EvalResult(SYNTHETIC, max_steps=500).table()
    text = write_rows_csv(rows, tmp_path / "t.csv").read_text().splitlines()
    header = text[0].split(",")
    assert "success_pct_ci_low" in header and "success_pct_ci_high" in header
    assert len(text) == 3


def test_both_weightings_are_named_columns_and_count_only_scored_steps(tmp_path):
    """``accuracy_episodes_pct`` / ``accuracy_steps_pct`` beside ``class_acc_pct``; the
    pooled one weighs each episode by its counted steps (``scored_steps``), a row without
    them (read from CSV) by ``steps``; an episode with nothing counted (NaN) is left out."""
    rows = [
        {**_row("cul_de_sac", 20, False, 10, 3), "scored_steps": 6, "class_accuracy": 3 / 6},
        {**_row("cul_de_sac", 20, True, 4, 4), "scored_steps": 4, "class_accuracy": 1.0},
        {**_row("cul_de_sac", 30, False, 5, 0), "scored_steps": 0, "agree_steps": 0,
         "class_accuracy": math.nan},
    ]
    result = EvalResult(rows, max_steps=500)
    (row,) = result.table()
    assert row["accuracy_episodes_pct"] == pytest.approx(100 * (0.5 + 1.0) / 2)
    assert row["accuracy_steps_pct"] == pytest.approx(100 * 7 / 10)
    assert row["class_acc_pct"] == row["accuracy_episodes_pct"]
    assert result.table(accuracy="step")[0]["class_acc_pct"] == row["accuracy_steps_pct"]
    (by20, by30) = result.by_length()
    assert by20["accuracy_steps_pct"] == pytest.approx(70.0) and math.isnan(by30["accuracy_steps_pct"])
    # the markdown names the weighting of its accuracy column
    assert "Class. Acc, mean of episodes (%)" in result.to_markdown().splitlines()[0]
    assert "Class. Acc, steps pooled (%)" in result.to_markdown(accuracy="step").splitlines()[0]
    assert "Class. Acc % (mean of episodes)" in comparison_markdown({"dnc": result})
    # the CSV has no scored_steps column (on the paper's maps it equals steps), so read
    # back every step weighs: (0.5 * 10 + 1.0 * 4) / (10 + 4) on the rows with an accuracy
    back = EvalResult.from_csv(result.to_csv(tmp_path / "e.csv"), max_steps=500)
    assert back.table()[0]["accuracy_steps_pct"] == pytest.approx(100 * (0.5 * 10 + 4) / 14)
