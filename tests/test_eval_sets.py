"""Tests of memnav_rl.evaluation.eval_sets: the paper's interpolation and extrapolation sets."""

from collections import Counter

import pytest

from memnav_rl.evaluation.eval_sets import (
    EVAL_SET_NAMES,
    EXTRAP_MAX_STEPS,
    INTERP_MAX_STEPS,
    eval_set,
    extrapolation_set,
    interpolation_set,
)


def test_interpolation_matches_paper_table_i_and_iii():
    ts = interpolation_set()
    assert ts.name == "interp" and len(ts) == 100
    assert ts.max_steps == INTERP_MAX_STEPS == 200  # Table III: "over 200 time steps ... failure"
    lengths = {m.length for m in ts.maps}
    assert lengths == set(range(3, 20, 2))  # Table I: 3-19 (odd)
    assert {m.orientation for m in ts.maps} == {0, 90, 180, 270}
    kinds = Counter(m.kind for m in ts.maps)
    assert kinds == {"cul_de_sac": 50, "parallel_walls": 50}
    # Every (length, orientation) combination appears for each kind (9 x 4 = 36 <= 50).
    for kind in kinds:
        combos = {(m.length, m.orientation) for m in ts.maps if m.kind == kind}
        assert len(combos) == 36
    # None of the interpolation lengths is a training length (2-20 even).
    assert not lengths & set(range(2, 21, 2))


def test_extrapolation_matches_paper_table_i_and_iv():
    ts = extrapolation_set()
    assert ts.name == "extrap" and ts.max_steps == EXTRAP_MAX_STEPS == 500
    per_length = Counter((m.length, m.kind) for m in ts.maps)
    assert set(per_length) == {
        (length, kind) for length in range(20, 121) for kind in ("cul_de_sac", "parallel_walls")
    }
    assert set(per_length.values()) == {1}  # exactly one of each kind per length
    assert len(ts) == 2 * 101
    assert {m.orientation for m in ts.maps} <= {0, 90, 180, 270}
    assert len({m.orientation for m in ts.maps}) == 4
    assert all(m.width == 1 for m in ts.maps)  # the paper's narrow corridor


def test_sets_are_fixed_by_seed_and_shared():
    assert interpolation_set(0) == interpolation_set(0)
    assert extrapolation_set(3).maps == extrapolation_set(3).maps
    assert interpolation_set(0).maps != interpolation_set(1).maps
    assert eval_set("interp", 2) == interpolation_set(2)
    assert eval_set("extrap") == extrapolation_set()
    assert EVAL_SET_NAMES == ("interp", "extrap")


def test_unknown_set_name():
    with pytest.raises(ValueError, match="train"):
        eval_set("train")
