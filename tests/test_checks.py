"""The shared argument checks and number helpers (memnav_rl/_checks.py)."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from memnav_rl._checks import (
    _as_labels,
    _as_signs,
    _fmt,
    _fmt_ci,
    _int_at_least,
    _nanmean,
    _positive_float,
    _positive_int,
)


@given(st.integers(-5, 50), st.integers(-3, 10))
def test_int_at_least_accepts_exactly_the_ints_from_the_minimum(value, minimum):
    if value >= minimum:
        got = _int_at_least("n", value, minimum)
        assert got == value and type(got) is int
        got = _int_at_least("n", np.int32(value), minimum)  # numpy ints are ints
        assert got == value and type(got) is int
    else:
        with pytest.raises(ValueError, match=rf"^n must be an int >= {minimum}, got {value}$"):
            _int_at_least("n", value, minimum)


@pytest.mark.parametrize("value", [True, False, 2.0, "3", None, np.float64(2.0), [1]])
def test_int_checks_refuse_bools_floats_strings_and_none(value):
    with pytest.raises(ValueError, match=rf"^size must be an int >= 1, got {re.escape(repr(value))}$"):
        _int_at_least("size", value)
    with pytest.raises(ValueError, match=rf"^size must be a positive int, got {re.escape(repr(value))}$"):
        _positive_int("size", value)


def test_allow_none_passes_none_and_says_so_in_the_error():
    assert _int_at_least("max_steps", None, allow_none=True) is None
    with pytest.raises(ValueError, match=r"^max_steps must be None or an int >= 1, got 2\.5$"):
        _int_at_least("max_steps", 2.5, allow_none=True)
    with pytest.raises(ValueError, match=r"^max_steps must be an int >= 1, got None$"):
        _int_at_least("max_steps", None)


def test_positive_int_boundary_and_type():
    assert _positive_int("k", 1) == 1
    assert type(_positive_int("k", np.int64(7))) is int
    with pytest.raises(ValueError, match=r"^k must be a positive int, got 0$"):
        _positive_int("k", 0)


@pytest.mark.parametrize(
    ("value", "ok"),
    [(1, True), (0.25, True), (np.float32(0.5), True), (np.int64(3), True),
     (0, False), (-1.0, False), (math.inf, False), (math.nan, False), (True, False),
     ("1", False), (None, False)],
)
def test_positive_float(value, ok):
    if ok:
        got = _positive_float("dt", value)
        assert type(got) is float and got == float(value)
    else:
        with pytest.raises(ValueError, match=r"^dt must be a positive finite number, got "):
            _positive_float("dt", value)


def test_as_labels_checks_shape_dtype_and_range():
    got = _as_labels("labels", torch.tensor([3, 0, 1]), 3, 4)
    assert got.dtype == np.int64 and got.tolist() == [3, 0, 1]
    with pytest.raises(ValueError, match=r"labels must have shape \[N\] = \(2,\) to match features"):
        _as_labels("labels", [0, 1, 1], 2, 4)
    with pytest.raises(TypeError, match=r"labels must be integers in 0\.\.3, got dtype bool"):
        _as_labels("labels", np.array([True, False]), 2, 4)
    with pytest.raises(TypeError, match="got dtype float64"):
        _as_labels("labels", [0.0, 1.0], 2, 4)
    with pytest.raises(ValueError, match=r"must lie in 0\.\.3 .* got values from -1 to 2"):
        _as_labels("labels", [2, -1], 2, 4)
    with pytest.raises(ValueError, match="got values from 0 to 4"):
        _as_labels("labels", [0, 4], 2, 4)


def test_as_signs_needs_both_classes_of_plus_minus_one():
    got = _as_signs("y", np.array([-1, 1, 1]), 3)
    assert got.dtype == np.float64 and got.tolist() == [-1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match=r"y must have shape \[N\] = \(2,\) to match X, got shape \(3,\)"):
        _as_signs("y", [1, -1, 1], 2)
    with pytest.raises(ValueError, match=r"only -1 and \+1, got values \[-1, 0, 1\]"):
        _as_signs("y", [1, 0, -1], 3)
    with pytest.raises(ValueError, match=r"both classes .* got only \[1\]"):
        _as_signs("y", [1, 1], 2)
    with pytest.raises(TypeError, match="dtype bool"):
        _as_signs("y", [True, False], 2)


@given(st.lists(st.one_of(st.floats(-1e6, 1e6), st.just(math.nan)), max_size=20))
def test_nanmean_is_numpy_nanmean_and_nan_when_nothing_is_left(values):
    got = _nanmean(iter(values))  # any iterable, e.g. a generator
    kept = [v for v in values if not math.isnan(v)]
    if kept:
        assert got == pytest.approx(float(np.nanmean(np.asarray(values, np.float64))), rel=1e-12)
        assert got == float(np.mean(np.asarray(kept, np.float64)))
    else:
        assert math.isnan(got)


def test_fmt_and_fmt_ci_against_hand_written_strings():
    assert _fmt(2.0 / 3.0, 3) == "0.667"
    assert _fmt(1234567.891, 1, grouping=True) == "1,234,567.9"
    assert _fmt(math.nan, 1) == "–"
    assert _fmt(math.nan, 1, missing="n/a") == "n/a"
    assert _fmt(math.inf, 2) == "inf"
    assert _fmt_ci(50.0, (40.04, 60.06), 1) == "50.0 [40.0, 60.1]"
    assert _fmt_ci(1.23456, (1.1, 1.4), 3) == "1.235 [1.100, 1.400]"
    assert _fmt_ci(math.nan, (math.nan, math.nan), 1) == "n/a"
