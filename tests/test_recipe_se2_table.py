"""recipes/se2_table.py: the SE(2) table from the runs' evaluation files, and the page rewrite."""

import math
from pathlib import Path

import pytest
import se2_table
import torch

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


# --- the teacher, the extra test sets, the targets and the zoo -------------------------------


def test_the_expert_option_reaches_the_recipe_and_an_unknown_one_is_refused(tmp_path, capsys):
    assert "env.expert=pursuit" in se2_table.run_overrides("ff", 0, 1000, "primitives", tmp_path)
    lattice = se2_table.run_overrides("ff", 0, 1000, "primitives", tmp_path, "both", "lattice")
    assert "env.expert=lattice" in lattice and "env.train_kind=null" in lattice
    with pytest.raises(ValueError, match=r"expert must be one of \('pursuit', 'lattice'\), got 'astar'"):
        se2_table.run_overrides("ff", 0, 1000, "primitives", tmp_path, "both", "astar")
    with pytest.raises(SystemExit):
        se2_table.main(["--expert", "astar", "--report-only", "--out", str(tmp_path)])
    assert "argument --expert: invalid choice: 'astar'" in capsys.readouterr().err
    # the recipe's own checks accept both names: they are its env.expert values
    import se2_utils
    assert set(se2_table.EXPERTS) == set(se2_utils.EXPERTS)


def _set_episode(kind, success, collision=False):
    return {**_episode(success, collision, 1.0 if success else math.nan, 10.0 if success else math.nan),
            "kind": kind}


def _write_set(out, arch, seed, name, hits):
    kind = se2_table.SETS[name][1]
    SE2EvalResult([_set_episode(kind, h, not h) for h in hits], 400, "primitives", label=arch).to_json(
        out / f"{arch}_seed{seed}" / se2_table.eval_file(name))


def test_the_sets_table_gives_each_sets_success_its_intervals_and_the_targets(tmp_path):
    from scipy.stats import t

    # LSTM: interp cul-de-sacs 100 / 90 %, parallel walls 100 / 100 %, extrap 60 / 80 %
    # DNC: one seed, 100 % interp, 90 % walls, no extrap JSON
    for seed, (culs, walls, extrap) in enumerate([(10, 10, 3), (9, 10, 4)]):
        _write_set(tmp_path, "lstm", seed, "interp_cul_de_sac", [True] * culs + [False] * (10 - culs))
        _write_set(tmp_path, "lstm", seed, "interp_parallel_walls", [True] * walls + [False] * (10 - walls))
        _write_set(tmp_path, "lstm", seed, "extrap_cul_de_sac", [True] * extrap + [False] * (5 - extrap))
    _write_set(tmp_path, "dnc", 0, "interp_cul_de_sac", [True] * 4)
    _write_set(tmp_path, "dnc", 0, "interp_parallel_walls", [True] * 9 + [False])
    text = se2_table.table(tmp_path, ["ff", "lstm", "dnc"], [0, 1], 1000, "primitives", "both",
                           expert="lattice", names=list(se2_table.SETS))
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
            for line in text.split("\n\n")[0].splitlines()[2:]}
    assert "FF" not in rows
    assert rows["LSTM"][:4] == ["0, 1", "95.0 (100.0, 90.0)", "100.0 (100.0, 100.0)", "70.0 (60.0, 80.0)"]
    # t over the seeds: 70 ± t_{0.975, 1} · s / √2 with s = √200, clipped to [0, 100]
    half = t.ppf(0.975, 1) * math.sqrt(200) / math.sqrt(2)
    assert rows["LSTM"][4] == f"[{max(0.0, 70 - half):.1f}, {min(100.0, 70 + half):.1f}]" == "[0.0, 100.0]"
    # Wilson over the 10 pooled episodes, 7 successes, by hand
    z, p, n = 1.959963984540054, 0.7, 10
    centre, width = (p + z * z / (2 * n)) / (1 + z * z / n), z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert rows["LSTM"][5] == f"[{100 * (centre - width):.1f}, {100 * (centre + width):.1f}]" == "[39.7, 89.2]"
    assert rows["DNC"][:4] == ["0", "100.0", "90.0", "–"] and rows["DNC"][4:] == ["–", "–"]
    assert ("Targets (greedy success):\n\n- LSTM on the interp cul-de-sacs (≥ 95 % on each seed): "
            "missed: seed 1 90.0 % (5.0 points short).\n- DNC") in text
    assert "DNC on the interp cul-de-sacs (≥ 95 % on each seed): met: seed 0 100.0 %; only seed 0 of 0, 1 on disk." in text
    assert "LSTM on the interp parallel walls (≥ 95 % mean over seeds): met: 100.0 %." in text
    assert "DNC on the interp parallel walls (≥ 95 % mean over seeds): missed: 90.0 % (5.0 points short)" in text
    assert "FF on the interp parallel walls (≥ 95 % mean over seeds): not measured (no run on disk)." in text
    # the detail tables: the walls' collisions are the failures written above
    walls = text.split("Interp parallel walls (10 maps per run")[1]
    assert "| DNC | 0 | 90.0 | 10.0 | 0.0 | 1.00 | 10.0 | 50.0 |" in walls
    assert "taught by the lattice expert" in text and "--train-kind both --expert lattice`" in text
    # the runs' own set only: today's table, unchanged
    only = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "primitives", "both")
    assert only.startswith(se2_table.DETAIL_HEAD) and "Targets" not in only


def _fake_run(out, arch, seed, finished=True):
    """A run folder as the results keep it: an untrained SE(2) policy's best.pt with the
    run's config, and (finished) its eval_interp.json."""
    from memnav_rl.modules import make_policy
    from memnav_rl.trainers.checkpoint import save_checkpoint

    run_dir = out / f"{arch}_seed{seed}"
    torch.manual_seed(seed)
    model = {"arch": arch, "obs_dim": 146, "num_actions": 7, "hidden": 8}
    env = {"name": "se2", "action": "primitives", "eval_kind": "cul_de_sac", "expert": "lattice"}
    policy = make_policy(**model)
    save_checkpoint(run_dir / "checkpoints" / "best.pt", policy, None, {"model": model, "env": env},
                    {"frames": 1000 + seed})
    if finished:
        _write_set(out, arch, seed, "interp_cul_de_sac", [True])
    return run_dir, policy


def test_set_eval_scores_best_pt_on_each_sets_maps_and_keeps_what_is_there(tmp_path, monkeypatch):
    import se2_utils

    from memnav_rl.evaluation import se2_eval_set

    calls = []

    def fake_evaluate(policy, maps, max_steps, **kwargs):
        calls.append(([(m.kind, m.length) for m in maps], max_steps, kwargs["action"]))
        return SE2EvalResult([_set_episode(m.kind, True) for m in maps], max_steps, kwargs["action"])

    monkeypatch.setattr(se2_utils, "evaluate_se2", fake_evaluate)
    run_dir, _ = _fake_run(tmp_path, "ff", 0)
    written = se2_table.set_eval(run_dir, list(se2_table.SETS))
    assert [p.name for p in written] == ["eval_interp_parallel_walls.json", "eval_extrap_cul_de_sac.json"]
    for (maps, max_steps, action), (set_name, kind) in zip(calls, [("interp", "parallel_walls"),
                                                                   ("extrap", "cul_de_sac")]):
        expected = [(m.kind, m.length) for m in se2_eval_set(set_name).maps if m.kind == kind]
        assert maps == expected and max_steps == se2_eval_set(set_name).max_steps
        assert action == "primitives"
    assert len(calls[0][0]) == 50 and len(calls[1][0]) == 101
    se2_table.set_eval(run_dir, list(se2_table.SETS))  # both JSONs there: nothing runs again
    assert len(calls) == 2
    (run_dir / "eval_extrap_cul_de_sac.json").unlink()
    (run_dir / "checkpoints" / "best.pt").unlink()  # a copy without its checkpoints: left as is
    assert [p.name for p in se2_table.set_eval(run_dir, list(se2_table.SETS))] == [
        "eval_interp_parallel_walls.json"]
    assert len(calls) == 2
    with pytest.raises(ValueError, match="set name must be one of"):
        se2_table.set_env({}, "extrap_walls")


def test_the_zoo_takes_the_lowest_finished_seeds_weights_and_its_env(tmp_path, monkeypatch):
    from memnav_rl.trainers import load_policy
    from memnav_rl.trainers.checkpoint import load_checkpoint

    _fake_run(tmp_path, "lstm", 0, finished=False)  # still training: not the zoo's
    _, seed1 = _fake_run(tmp_path, "lstm", 1)
    _fake_run(tmp_path, "lstm", 2)
    written = se2_table.write_zoo(tmp_path, tmp_path / "zoo", ["ff", "lstm"], [2, 1, 0])
    assert written == [tmp_path / "zoo" / "se2_lstm.pt"]
    policy, config = load_policy(written[0])
    assert config["env"]["name"] == "se2" and config["env"]["expert"] == "lattice"
    assert config["source"] is None  # a run outside the repository: no machine's path kept
    ckpt = load_checkpoint(written[0])
    assert ckpt["optimizer"] is None and ckpt["counters"] == {"frames": 1001, "seed": 1}
    monkeypatch.setattr(se2_table, "REPO", tmp_path.parent)  # a run inside the repository:
    _, config = load_policy(se2_table.write_zoo(tmp_path, tmp_path / "zoo", ["lstm"], [1])[0])
    assert config["source"] == f"{tmp_path.name}/lstm_seed1"  # its path relative to it
    for key, value in seed1.state_dict().items():
        assert torch.equal(policy.state_dict()[key], value), key


ZOO = Path(__file__).resolve().parents[1] / "results" / "zoo"
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("arch", ["ff", "lstm", "dnc"])
def test_the_committed_se2_zoo_policy_is_the_primitives_interface_and_drives_as_its_run(arch):
    from memnav_rl.envs import SE2NavEnv
    from memnav_rl.envs.se2 import DEFAULT_PRIMITIVES
    from memnav_rl.evaluation import evaluate_se2, se2_eval_set
    from memnav_rl.trainers import load_policy
    from memnav_rl.trainers.checkpoint import load_checkpoint

    path = ZOO / f"se2_{arch}.pt"
    policy, config = load_policy(path)
    assert load_checkpoint(path)["optimizer"] is None  # weights only
    assert config["env"]["name"] == "se2" and config["env"]["action"] == "primitives"
    assert config["env"]["expert"] == "lattice"
    assert policy.config["arch"] == arch and "action" not in policy.config  # the categorical head
    probe = SE2NavEnv(se2_eval_set("interp").maps[:1], batch_size=[1])
    assert policy.config["obs_dim"] == probe.observation_spec["observation"].shape[-1] == 146
    assert policy.config["num_actions"] == len(DEFAULT_PRIMITIVES) == 7
    # the zoo's weights are the run's best.pt: greedy, they drive the first interp cul-de-sacs
    # (and the first one the run failed, if any) exactly as the run's committed evaluation says
    seed = load_checkpoint(path)["counters"]["seed"]
    assert config["source"].endswith(f"/{arch}_seed{seed}")  # the run it came from, committed
    ref = SE2EvalResult.from_json(REPO / config["source"] / "eval_interp.json").episodes
    culs = [m for m in se2_eval_set("interp").maps if m.kind == "cul_de_sac"]
    picks = [0, 1, *[i for i, e in enumerate(ref) if not e["success"]][:1]]
    got = evaluate_se2(policy, [culs[i] for i in picks], 400, action="primitives").episodes
    for i, e in zip(picks, got):
        assert (e["success"], e["collision"], e["steps"]) == (ref[i]["success"], ref[i]["collision"], ref[i]["steps"])
        assert e["path_length"] == pytest.approx(ref[i]["path_length"], abs=1e-6)


def _row(length, success, collision=False, cycle=None):
    row = {**_episode(success, collision), "length": length}
    if cycle is not None:
        row["cycle"] = cycle
    return row


def test_the_pictures_show_the_longest_u_solved_and_the_longest_failed():
    rows = [_row(3, False, True), _row(9, True), _row(9, True), _row(5, False), _row(9, False),
            _row(7, True)]
    assert se2_table.pick_episodes(SE2EvalResult(rows, 400, "primitives")) == [1, 4]
    solved = [_row(3, True), _row(5, True), _row(5, True)]
    assert se2_table.pick_episodes(SE2EvalResult(solved, 400, "primitives")) == [1]
    failed = [_row(3, False, True), _row(5, False, True)]
    assert se2_table.pick_episodes(SE2EvalResult(failed, 400, "primitives")) == [1]
    assert [se2_table.outcome(r) for r in (_row(3, True), _row(3, False, True),
                                           _row(3, False, cycle=True), _row(3, False, cycle=False),
                                           _row(3, False))] == [
        "success", "collision", "cycle", "time-out", "time-out"]


def test_the_old_runs_time_outs_bound_their_cycles_and_the_zoo_s_are_counted(tmp_path):
    # before: JSON without the "cycle" field; seed 0: 2 time-outs, a collision, a success;
    # seed 1: 1 time-out of 4
    _write(tmp_path, "lstm", 0, [_row(3, False), _row(5, False), _row(7, False, True), _row(9, True)])
    _write(tmp_path, "lstm", 1, [_row(3, True), _row(5, True), _row(7, False), _row(9, True)])
    after = {"lstm": SE2EvalResult([_row(3, False, cycle=True), _row(5, False, cycle=False),
                                    _row(7, True, cycle=False), _row(9, True, cycle=False)],
                                   400, "primitives", extra={"seed": 0})}
    rows = se2_table.cycle_rows(after, tmp_path, ["ff", "lstm"], [0, 1])
    assert rows == [
        {"teacher": "pursuit", "arch": "lstm", "seed": 0, "episodes": 4, "timeouts": 2, "cycles": None},
        {"teacher": "pursuit", "arch": "lstm", "seed": 1, "episodes": 4, "timeouts": 1, "cycles": None},
        {"teacher": "lattice", "arch": "lstm", "seed": 0, "episodes": 4, "timeouts": 2, "cycles": 1},
    ]
    text = se2_table.cycles_table(rows, ["ff", "lstm"], tmp_path, [tmp_path / "p.png"], "cmd")
    (line,) = [x for x in text.splitlines() if x.startswith("| LSTM")]
    assert [c.strip() for c in line.split("|")[1:-1]] == [
        "LSTM", "0, 1", "3 of 8 (2, 1)", "0", "1 of 4", "2 of 4"]
    assert "| FF" not in text and "upper bound" in text and "Generated by `cmd`." in text
    # JSON that has the field gives the exact count beside the bound
    exact = [{**r, "cycles": 1} for r in rows[:2]] + rows[2:]
    assert "3 of 8 (2, 1); cycles: 2 |" in se2_table.cycles_table(exact, ["lstm"], tmp_path, [], "c")


def test_the_pictures_command_draws_counts_and_rewrites_its_own_marker(tmp_path, monkeypatch, capsys):
    import se2_utils

    from memnav_rl.envs import MapSpec
    from memnav_rl.evaluation import evaluate_se2
    from memnav_rl.experts import SE2ExpertPolicy

    maps = [MapSpec("cul_de_sac", 3, 0), MapSpec("cul_de_sac", 5, 90)]
    straight = lambda td: td.set("action", torch.zeros(td.shape[0], dtype=torch.long))  # noqa: E731
    results = {"ff": evaluate_se2(SE2ExpertPolicy("primitives"), maps, 300, label="ff"),
               "dnc": evaluate_se2(straight, maps, 300, label="dnc")}
    results["ff"].extra["seed"] = results["dnc"].extra["seed"] = 0
    monkeypatch.setattr(se2_table, "zoo_results", lambda zoo, archs: results)
    monkeypatch.setattr(se2_utils, "maps_of", lambda name, kind=None, stride=1: maps)
    _write(tmp_path / "before", "dnc", 0, [_row(3, False), _row(5, False, True)])
    page = tmp_path / "page.md"
    page.write_text(f"{se2_table.START}\nmain\n{se2_table.END}\n<!-- se2-cycles:start -->\nold\n"
                    "<!-- se2-cycles:end -->\n")
    out = tmp_path / "pics"
    se2_table.main(["--pictures", str(out), "--before", str(tmp_path / "before"), "--docs", str(page)])
    # the expert solves both (the longest, L=5, is drawn); straight ahead collides in both
    # (the longest failed, L=5, is drawn)
    assert sorted(p.name for p in out.glob("*.png")) == [
        "dnc_interp_001_cul_de_sac_L5_90deg_collision.png",
        "ff_interp_001_cul_de_sac_L5_90deg_success.png"]
    assert (out / "cycles.csv").read_text().splitlines() == [
        "teacher,arch,seed,episodes,timeouts,cycles", "lattice,ff,0,2,0,0",
        "pursuit,dnc,0,2,1,", "lattice,dnc,0,2,0,0"]
    text = page.read_text()
    assert f"{se2_table.START}\nmain\n{se2_table.END}" in text  # the main table is left alone
    assert "| DNC | 0 | 1 of 2 | 0 | 0 of 2 | 0 of 2 |" in text
    assert f"--pictures {out} --before {tmp_path / 'before'}`" in text
    # the images are linked from the page's folder, and from cycles.md's in cycles.md
    assert "(pics/ff_interp_001_cul_de_sac_L5_90deg_success.png)" in text
    assert "(ff_interp_001_cul_de_sac_L5_90deg_success.png)" in (out / "cycles.md").read_text()


def test_the_mixture_head_reaches_the_recipe_and_only_with_continuous_actions(tmp_path, capsys):
    mixture = se2_table.run_overrides("lstm", 0, 3000, "continuous", tmp_path, "both",
                                      "lattice", "mixture")
    assert "env.continuous_head=mixture" in mixture and "env.action=continuous" in mixture
    gaussian = se2_table.run_overrides("lstm", 0, 3000, "continuous", tmp_path)
    assert "env.continuous_head=gaussian" in gaussian
    assert not any("continuous_head" in o for o in
                   se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path))
    with pytest.raises(ValueError, match="needs action 'continuous'"):
        se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, head="mixture")
    with pytest.raises(ValueError, match="head must be one of"):
        se2_table.run_overrides("lstm", 0, 3000, "continuous", tmp_path, head="flow")
    with pytest.raises(SystemExit):
        se2_table.main(["--report-only", "--head", "mixture", "--out", str(tmp_path)])
    assert "add --action continuous" in capsys.readouterr().err
    k7 = se2_table.run_overrides("lstm", 0, 3000, "continuous", tmp_path, head="mixture",
                                 components=7)
    assert "env.components=7" in k7
    with pytest.raises(ValueError, match="needs head 'mixture'"):
        se2_table.run_overrides("lstm", 0, 3000, "continuous", tmp_path, components=7)
    with pytest.raises(SystemExit):
        se2_table.main(["--report-only", "--action", "continuous", "--components", "0",
                        "--head", "mixture", "--out", str(tmp_path)])
    assert "--components must be >= 1" in capsys.readouterr().err


def test_the_mixture_table_judges_the_continuous_targets(tmp_path):
    # interp cul-de-sacs 100 % and 60 %: mean 80 %, 5 points short of 85; walls 100 %, 90 %
    for seed, (culs, walls) in enumerate([(5, 10), (3, 9)]):
        _write(tmp_path, "lstm", seed, [_episode(i < culs, i >= culs) for i in range(5)])
        SE2EvalResult([_episode(i < walls, False) for i in range(10)], 400, "continuous",
                      label="lstm").to_json(
            tmp_path / f"lstm_seed{seed}" / "eval_interp_parallel_walls.json")
    names = ["interp_cul_de_sac", "interp_parallel_walls"]
    text = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "continuous", "both",
                           expert="lattice", names=names, head="mixture")
    assert ("LSTM on the interp cul-de-sacs (≥ 85 % mean over seeds): missed: 80.0 % "
            "(5.0 points short).") in text
    assert "LSTM on the interp parallel walls (≥ 90 % mean over seeds): met: 95.0 %." in text
    assert "≥ 95 %" not in text  # the primitives' targets are not judged here
    assert "--action continuous --head mixture --train-kind both --expert lattice" in text
    k7 = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "continuous", "both",
                         expert="lattice", names=names, head="mixture", components=7)
    assert "--head mixture --components 7 --train-kind both" in k7
    offsets = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "primitives", "both",
                              expert="lattice", start_offsets=[2, 3, 4])
    assert "--frames 1000 --start-offsets 2 3 4 --train-kind both" in offsets
    assert "env.start_offsets=[2,3,4]" in se2_table.run_overrides(
        "lstm", 0, 3000, "primitives", tmp_path, start_offsets=[2, 3, 4])
    anchored = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "continuous", "both",
                               expert="lattice", names=names, head="anchored")
    assert "--head anchored --train-kind both" in anchored
    assert "LSTM on the interp parallel walls (≥ 90 % mean over seeds): met: 95.0 %." in anchored
    assert "env.continuous_head=anchored" in se2_table.run_overrides(
        "lstm", 0, 3000, "continuous", tmp_path, head="anchored")
    windowed = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "primitives", "both",
                               expert="lattice", window=20)
    assert "--frames 1000 --window 20 --train-kind both" in windowed
    overrides = se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, window=20)
    assert "collector.window=20" in overrides
    assert not any(o.startswith("collector.window") for o in se2_table.run_overrides(
        "lstm", 0, 3000, "primitives", tmp_path))
    with pytest.raises(ValueError, match="window"):
        se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, window=0)
    noisy = se2_table.table(tmp_path, ["lstm"], [0, 1], 1000, "primitives", "both",
                            expert="lattice", noise=0.1)
    assert "--frames 1000 --noise 0.1 --train-kind both" in noisy
    assert "loss.noise=0.1" in se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path,
                                                       noise=0.1)
    with pytest.raises(ValueError, match="noise"):
        se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, noise=1.5)
    dart = se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, noise=0.1,
                                   noise_on="expert")
    assert dart[dart.index("loss.noise=0.1") + 1] == "loss.noise_on=expert"
    assert "--noise 0.1 --noise-on expert --train-kind both" in se2_table.table(
        tmp_path, ["lstm"], [0], 1000, "primitives", "both", expert="lattice", noise=0.1,
        noise_on="expert")
    scheduled = se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, noise=0.1,
                                        noise_to=0.0)
    assert "loss.noise={start:0.1,end:0.0,frames:3000}" in scheduled
    assert not any(o.startswith("loss.noise=0") for o in scheduled)
    assert "--noise 0.1 --noise-to 0.0 --train-kind both" in se2_table.table(
        tmp_path, ["lstm"], [0], 1000, "primitives", "both", expert="lattice", noise=0.1,
        noise_to=0.0)
    with pytest.raises(ValueError, match="noise_to"):
        se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, noise_to=0.0)
    with pytest.raises(ValueError, match="noise_on"):
        se2_table.run_overrides("lstm", 0, 3000, "primitives", tmp_path, noise=0.1, noise_on="x")
