"""Tests of memnav_rl.evaluation.paper_tables: the published Tables III and IV."""

import pytest

from memnav_rl.evaluation.paper_tables import ARCH_NAMES, KIND_NAMES, PAPER_RESULTS, paper_table


def test_every_cell_of_both_tables_present():
    for test_set in ("interp", "extrap"):
        assert set(PAPER_RESULTS[test_set]) == set(ARCH_NAMES)
        for arch in ARCH_NAMES:
            assert set(PAPER_RESULTS[test_set][arch]) == set(KIND_NAMES)


def test_spot_values_as_printed_in_the_paper():
    # Table III (interpolation), FF cul-de-sac; Table IV (extrapolation), DNC LSTM parallel walls.
    assert PAPER_RESULTS["interp"]["ff"]["cul_de_sac"] == {
        "success_pct": 52.0,
        "class_acc_pct": 54.1,
        "astar_ratio": 0.709,
    }
    assert PAPER_RESULTS["extrap"]["dnc"]["parallel_walls"] == {
        "success_pct": 56.5,
        "class_acc_pct": 65.9,
        "astar_ratio": 1.781,
    }
    assert PAPER_RESULTS["extrap"]["lstm"]["parallel_walls"]["astar_ratio"] == 1.660


def test_paper_claims_hold_in_the_table():
    # §VII: "the LSTM is able to successfully complete all episodes" (extrapolation) and
    # every memory network has 100 % interpolation success.
    ext = PAPER_RESULTS["extrap"]
    assert all(ext["lstm"][k]["success_pct"] == 100.0 for k in KIND_NAMES)
    for arch in ("lstm", "dnc", "dnc_reg"):
        assert all(PAPER_RESULTS["interp"][arch][k]["success_pct"] == 100.0 for k in KIND_NAMES)
    # DNC LSTM completes "~55 %" of the extrapolation episodes.
    mean = (
        ext["dnc"]["parallel_walls"]["success_pct"] + ext["dnc"]["cul_de_sac"]["success_pct"]
    ) / 2
    assert mean == pytest.approx(55.5)


def test_paper_table_rows_order_and_source():
    rows = paper_table("interp")
    assert [(r["arch"], r["kind"]) for r in rows[:2]] == [
        ("ff", "parallel_walls"),
        ("ff", "cul_de_sac"),
    ]
    assert len(rows) == 8
    assert all("Table III" in r["source"] for r in rows)
    with pytest.raises(ValueError, match="test_set"):
        paper_table("train")
