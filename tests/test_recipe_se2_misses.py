"""recipes/se2_misses.py: the interp lengths each run misses, per table and pooled."""

import pytest
import se2_misses

from memnav_rl.evaluation import SE2EvalResult


def _runs(out, arch, seed, outcomes):
    """A run whose interp cul-de-sacs are ``outcomes``: ``(length, success)`` pairs."""
    rows = [{"kind": "cul_de_sac", "length": n, "success": ok, "collision": not ok,
             "truncated": False} for n, ok in outcomes]
    SE2EvalResult(rows, 400, "primitives", label=arch).to_json(out / f"{arch}_seed{seed}" / "eval_interp.json")


def _cells(line):
    return [c.strip() for c in line.split("|")[1:-1]]


def test_each_run_s_missed_lengths_are_counted_per_table_and_pooled(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    # table a: lstm seed 0 solves all; seed 1 misses one of two length-3 maps and length 7;
    # seed 2 misses length 3 only. table b: lstm seed 5 misses 9; dnc seed 0 solves all.
    _runs(a, "lstm", 0, [(3, True), (3, True), (7, True)])
    _runs(a, "lstm", 1, [(3, False), (3, True), (7, False)])
    _runs(a, "lstm", 2, [(3, False), (3, False), (7, True)])
    _runs(b, "lstm", 5, [(3, True), (9, False)])
    _runs(b, "dnc", 0, [(3, True), (9, True)])
    (a / "lstm_seed9").mkdir()  # still training: no evaluation, not a run yet
    assert se2_misses.run_misses(a, "lstm") == {0: [], 1: [3, 7], 2: [3]}
    text = se2_misses.misses_table([a, b], ["lstm", "dnc", "ff"])
    lines = text.splitlines()
    assert _cells(lines[2]) == [f"`{a}`", "LSTM", "0, 1, 2", "1 of 3", "2 of 3", "1 of 3",
                                "0: –; 1: 3, 7; 2: 3"]
    assert _cells(lines[3]) == [f"`{b}`", "LSTM", "5", "0 of 1", "0 of 1", "1 of 1", "5: 9"]
    assert _cells(lines[4])[1:] == ["DNC", "0", "1 of 1", "0 of 1", "0 of 1", "0: –"]
    pooled = [x for x in lines if x.startswith("| **all")]
    assert _cells(pooled[0]) == ["**all of the above**", "LSTM", "–", "1 of 4", "2 of 4", "2 of 4", "–"]
    assert len(pooled) == 2 and "FF" not in text  # no ff runs: no rows


def test_no_runs_and_a_missing_directory_are_refused(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="no runs of"):
        se2_misses.misses_table([tmp_path / "empty"], ["lstm"])
    with pytest.raises(SystemExit):
        se2_misses.main([str(tmp_path / "nowhere")])
    assert "no such table directory" in capsys.readouterr().err


def test_the_page_gets_the_table_between_its_markers(tmp_path):
    _runs(tmp_path / "t", "dnc", 1, [(3, False), (5, True)])
    page = tmp_path / "page.md"
    page.write_text("a\n<!-- m:start -->\nold\n<!-- m:end -->\nb\n")
    se2_misses.main([str(tmp_path / "t"), "--archs", "dnc", "--docs", str(page), "--marker", "m"])
    text = page.read_text()
    assert "old" not in text and text.startswith("a\n<!-- m:start -->\n| Table |")
    assert "| DNC | 1 | 0 of 1 | 1 of 1 | 0 of 1 | 1: 3 |" in text and text.endswith("<!-- m:end -->\nb\n")
