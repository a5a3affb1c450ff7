"""recipes/se2_table.py: the SE(2) table from the runs' evaluation files, and the page rewrite."""

import math

import pytest
import se2_table

from memnav_rl.evaluation import SE2EvalResult


def _episode(success, collision, ratio=math.nan, time=math.nan, agreement=0.5):
    return {"kind": "cul_de_sac", "length": 3, "success": success, "collision": collision,
            "truncated": not (success or collision), "path_ratio": ratio, "time_to_goal": time,
            "agreement": agreement, "action_error": math.nan}


def _write(out, arch, seed, episodes):
    SE2EvalResult(episodes, 400, "primitives", label=arch).to_json(
        out / f"{arch}_seed{seed}" / "eval_interp.json")


def test_the_table_averages_seeds_and_lists_each(tmp_path):
    _write(tmp_path, "ff", 0, [_episode(False, True), _episode(False, False)])
    _write(tmp_path, "ff", 1, [_episode(True, False, 1.5, 20.0), _episode(False, True)])
    _write(tmp_path, "lstm", 0, [_episode(True, False, 1.1, 10.0, 1.0), _episode(True, False, 1.3, 30.0, 1.0)])
    text = se2_table.table(tmp_path, ["ff", "lstm", "dnc"], [0, 1], 1000, "primitives")
    rows = {line.split("|")[1].strip(): line.split("|") for line in text.splitlines()
            if line.startswith("| FF") or line.startswith("| LSTM")}
    assert rows["FF"][2].strip() == "0, 1"
    assert rows["FF"][3].strip() == "25.0 (0.0, 50.0)"  # success: seed 0 none, seed 1 half
    assert rows["FF"][4].strip() == "50.0 (50.0, 50.0)"  # one collision of two each
    assert rows["FF"][5].strip() == "25.0 (50.0, 0.0)"  # time-outs
    assert rows["FF"][6].strip() == "1.50 (–, 1.50)"  # seed 0 has no successful episode
    assert rows["LSTM"][3].strip() == "100.0" and rows["LSTM"][6].strip() == "1.20"
    assert rows["LSTM"][7].strip() == "20.0" and rows["LSTM"][8].strip() == "100.0"
    assert "| DNC" not in text  # no run on disk
    assert "2 interp cul-de-sacs per run" in text and "--seeds 0 1 --frames 1000`" in text
    both = se2_table.table(tmp_path, ["ff"], [0], 1000, "continuous", "both")
    assert "on the train maps" in both and "--action continuous --train-kind both`" in both


def test_the_page_is_rewritten_between_its_markers_only(tmp_path):
    page = tmp_path / "page.md"
    page.write_text(f"before\n{se2_table.START}\nold\n{se2_table.END}\nafter\n")
    se2_table._write_docs(page, "new table")
    assert page.read_text() == f"before\n{se2_table.START}\nnew table\n{se2_table.END}\nafter\n"
    bare = tmp_path / "bare.md"
    bare.write_text("no markers")
    with pytest.raises(SystemExit, match="has no"):
        se2_table._write_docs(bare, "x")


def test_report_only_writes_table_md_and_refuses_tiny_budgets(tmp_path, capsys):
    _write(tmp_path, "ff", 0, [_episode(False, True)])
    se2_table.main(["--report-only", "--out", str(tmp_path), "--seeds", "0", "--archs", "ff"])
    assert "| FF | 0 | 0.0 | 100.0 |" in (tmp_path / "table.md").read_text()
    with pytest.raises(SystemExit):
        se2_table.main(["--frames", "10", "--out", str(tmp_path)])
    assert "--frames must be >= 160" in capsys.readouterr().err


def test_run_overrides_pick_the_training_maps_and_evaluate_on_cul_de_sacs(tmp_path):
    culs = se2_table.run_overrides("lstm", 1, 3000, "continuous", tmp_path)
    both = se2_table.run_overrides("lstm", 1, 3000, "continuous", tmp_path, "both")
    assert "env.train_kind=cul_de_sac" in culs and "env.train_kind=null" in both
    for overrides in (culs, both):
        assert "env.eval_kind=cul_de_sac" in overrides and "env.seed=1" in overrides
        assert "loss.beta.frames=1500" in overrides and "env.action=continuous" in overrides


def test_a_named_marker_rewrites_its_own_table_only(tmp_path):
    page = tmp_path / "page.md"
    a_start, a_end = se2_table.markers()
    b_start, b_end = se2_table.markers("other")
    page.write_text(f"{a_start}\nA\n{a_end}\n{b_start}\nB\n{b_end}\n")
    se2_table._write_docs(page, "new B", "other")
    assert page.read_text() == f"{a_start}\nA\n{a_end}\n{b_start}\nnew B\n{b_end}\n"


def test_the_run_overrides_read_back_through_hydras_grammar(tmp_path):
    # An output folder with '=' and a quote in its name (as the study's sweep names have '=')
    # reaches the recipe verbatim.
    from hydra.core.override_parser.overrides_parser import OverridesParser

    out = tmp_path / "se2 l2=1e+02 it's"
    overrides = se2_table.run_overrides("lstm", 1, 1000, "primitives", out, "cul_de_sac")
    values = {o.key_or_group: o.value() for o in OverridesParser.create().parse_overrides(overrides)}
    assert values["logger.log_dir"] == str(out)
    assert values["hydra.run.dir"] == str(out / "lstm_seed1" / "hydra")
    assert values["model.arch"] == "lstm" and values["env.seed"] == 1


def test_the_sampled_column_averages_each_runs_draws_then_the_seeds(tmp_path):
    _write(tmp_path, "lstm", 0, [_episode(False, False)] * 2)
    _write(tmp_path, "lstm", 1, [_episode(False, False)] * 2)
    draws = {0: [[True, False], [True, True]], 1: [[False, False], [True, False]]}  # per seed, per draw
    for seed, per_draw in draws.items():
        for k, hits in enumerate(per_draw):
            SE2EvalResult([_episode(h, False) for h in hits], 400, "primitives").to_json(
                tmp_path / f"lstm_seed{seed}" / se2_table.SAMPLED.format(draw=k))
    text = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "primitives", "both", draws=2)
    row = next(line.split("|") for line in text.splitlines() if line.startswith("| LSTM"))
    assert row[3].strip() == "0.0 (0.0, 0.0)"  # greedy
    assert row[9].strip() == "50.0 (75.0, 25.0)"  # sampled: seed 0 (50 + 100) / 2, seed 1 (0 + 50) / 2
    assert "Success %, sampled (2 draws)" in text and "--sampled 2`" in text


def test_the_table_says_whether_each_memory_arch_is_above_the_ff(tmp_path):
    _write(tmp_path, "ff", 0, [_episode(True, False, 1.0, 1.0), _episode(False, True)])  # 50 %
    _write(tmp_path, "lstm", 0, [_episode(True, False, 1.0, 1.0)] * 2)  # 100 %
    _write(tmp_path, "dnc", 0, [_episode(False, True)] * 2)  # 0 %
    text = se2_table.table(tmp_path, ["ff", "lstm", "dnc"], [0], 1000, "primitives")
    assert "greedy: FF 50.0 %, LSTM 100.0 % (above the FF), DNC 0.0 % (not above the FF)." in text
