"""tools/mutate.py (``make mutate``): the scratch project's mutmut settings and module list."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import mutate

ROOT = Path(__file__).resolve().parents[1]
tomllib = mutate.tomllib  # the standard library from Python 3.11, toml before


@pytest.mark.parametrize("name", list(mutate.MODULES))
def test_every_listed_module_and_its_tests_exist(name):
    # a module moved by a refactor must be moved here too, or its mutants go untested
    module = mutate.MODULES[name]
    assert (ROOT / module.path).is_file(), module.path
    for test in module.tests:
        assert (ROOT / test).is_file(), test


def test_the_scratch_pyproject_narrows_mutmut_to_one_module_and_its_tests():
    module = mutate.MODULES["async_dagger"]
    data = tomllib.loads(mutate._pyproject(module))
    ours = tomllib.loads((ROOT / "pyproject.toml").read_text())
    settings = data["tool"]["mutmut"]
    assert settings["only_mutate"] == ["memnav_rl/trainers/async_dagger.py"]
    assert settings["pytest_add_cli_args_test_selection"] == [
        "tests/test_async_dagger.py", "-k", module.deselect,
    ]
    # the rest of the repository's table and file are kept as they are
    for key, value in ours["tool"]["mutmut"].items():
        assert settings[key] == value, key
    assert data["tool"]["pytest"] == ours["tool"]["pytest"]
    assert data["project"] == ours["project"]


def test_mutant_globs_follow_mutmut_s_names_of_functions_and_methods():
    from fnmatch import fnmatchcase

    mixing = mutate.Module("memnav_rl/trainers/expert_mixing.py", (), names=("_check_beta",))
    assert any(fnmatchcase("memnav_rl.trainers.expert_mixing.x__check_beta__mutmut_3", g)
               for g in mutate._mutant_globs(mixing))
    globs = mutate._mutant_globs(mutate.MODULES["async_dagger"])
    prefix = "memnav_rl.trainers.async_dagger."
    assert any(fnmatchcase(prefix + "xǁGreedyValidationǁ__call____mutmut_12", g) for g in globs)
    assert not any(fnmatchcase(prefix + "xǁAsyncDAggerǁupdate__mutmut_1", g) for g in globs)
    assert mutate._mutant_globs(mutate.MODULES["confidence"]) == []


# What `mutmut show` prints for a mutant: its status, then a unified diff of the function.
_SHOWN = """# memnav_rl.evaluation.confidence.x_wilson__mutmut_7: survived
--- memnav_rl/evaluation/confidence.py
+++ memnav_rl/evaluation/confidence.py
@@ -1,4 +1,3 @@
 def wilson(k, n, z=1.96):
-    n = max(n, 1)
-    p = k / n
+    p = k * n
     return p
"""


def test_the_change_of_a_diff_is_its_hunks_minus_and_plus_lines_only():
    # the file headers, the hunk line and the context are left out
    assert mutate.change_of(_SHOWN) == "-    n = max(n, 1)\n-    p = k / n\n+    p = k * n"
    assert mutate.change_of("# x: survived\n") == ""


def _entry(change, why="the default every caller passes"):
    return {"change": change, "why": why}


def test_a_module_passes_at_90_percent_killed_or_with_every_survivor_named():
    m = "memnav_rl.m.x_f__mutmut_"
    statuses = {f"{m}{i}": "killed" for i in range(8)} | {f"{m}8": "survived", f"{m}9": "survived"}
    changes = {f"{m}8": "-a\n+b", f"{m}9": "-c\n+d"}
    # both survivors named with the change they make: 80 % killed, but it passes
    both = {f"{m}8": _entry("-a\n+b"), f"{m}9": _entry("\n-c\n+d\n")}  # ends stripped
    s = mutate.classify("x", statuses, changes, both)
    assert (s.total, s.killed, s.named, s.unexplained, s.passes) == (10, 8, [f"{m}8", f"{m}9"], [], True)
    # one named, one not: fails
    s = mutate.classify("x", statuses, changes, {f"{m}8": both[f"{m}8"]})
    assert (s.named, s.unexplained, s.passes) == ([f"{m}8"], [f"{m}9"], False)
    # a draft (empty why) names nothing; an entry whose change is no longer the mutant's is stale
    s = mutate.classify("x", statuses, changes, {f"{m}8": _entry("-a\n+b", why=" "),
                                                 f"{m}9": _entry("-c\n+e")})
    assert (s.named, s.unexplained, s.stale, s.passes) == ([], [f"{m}8", f"{m}9"], [f"{m}9"], False)
    # 9 of 10 killed passes unnamed; timeouts count as killed; an entry for a killed mutant is obsolete
    statuses[f"{m}8"] = "timeout"
    s = mutate.classify("x", statuses, changes, {f"{m}3": _entry("-q\n+r")})
    assert (s.killed, s.score, s.unexplained, s.obsolete, s.passes) == (9, 0.9, [f"{m}9"], [f"{m}3"], True)
    statuses[f"{m}7"] = "suspicious"  # not a kill
    assert not mutate.classify("x", statuses, changes, {}).passes
    assert mutate.classify("x", {}, {}, {}).passes


def test_equivalents_file_errors_name_the_entry(tmp_path):
    path = tmp_path / "eq.toml"
    assert mutate.load_equivalents(tmp_path / "absent.toml") == {}
    path.write_text('[nosuch."a.x_f__mutmut_1"]\nchange = "-a"\nwhy = "w"\n')
    with pytest.raises(SystemExit, match=r"\[nosuch\] is not a module of MODULES"):
        mutate.load_equivalents(path)
    path.write_text('[rollout."a.x_f__mutmut_1"]\nchange = "-a"\n')
    with pytest.raises(SystemExit, match=r'\[rollout\."a\.x_f__mutmut_1"\] needs a change and a why'):
        mutate.load_equivalents(path)
    path.write_text("[rollout\nchange = ")
    with pytest.raises(SystemExit, match="not valid TOML"):
        mutate.load_equivalents(path)


def test_a_draft_filled_in_names_its_survivors(tmp_path):
    m = "memnav_rl._rollout.x__rollout__mutmut_"
    statuses = {f"{m}1": "survived", f"{m}2": "killed", f"{m}3": "no tests"}
    changes = {f"{m}1": "-    n = 0\n+    n = 1", f"{m}3": "-    s = 'a'''\n+    s = None"}
    stale = {f"{m}3": _entry("-old\n+old", why="it was equivalent")}
    score = mutate.classify("rollout", statuses, changes, stale)
    text = mutate.draft([score], changes, {"rollout": stale})
    assert "# was: it was equivalent" in text and text.count('why = ""') == 2
    path = tmp_path / "eq.toml"
    path.write_text(text.replace('why = ""', 'why = "read: equivalent"'))
    entries = mutate.load_equivalents(path)["rollout"]
    assert {k: v["change"].strip() for k, v in entries.items()} == changes
    filled = mutate.classify("rollout", statuses, changes, entries)
    assert (filled.named, filled.unexplained, filled.passes) == ([f"{m}1", f"{m}3"], [], True)
    assert "| rollout | 3 | 1 | 33.3 % | 2 | 0 | yes |" in mutate.report([filled])


def test_make_mutate_exits_1_when_a_module_does_not_pass(monkeypatch, tmp_path, capsys):
    m = "memnav_rl.evaluation.confidence.x_wilson__mutmut_"
    runs = {"confidence": ({f"{m}1": "survived", f"{m}2": "killed"}, {f"{m}1": "-a\n+b"}),
            "results": ({"memnav_rl.evaluation.results.x_g__mutmut_1": "killed"}, {})}
    monkeypatch.setattr(mutate, "run_module", lambda name, module, jobs, show: runs[name])
    draft = tmp_path / "draft.toml"
    monkeypatch.setattr(sys, "argv", ["mutate.py", "confidence", "results", "--equivalents",
                                      str(tmp_path / "none.toml"), "--draft", str(draft)])
    with pytest.raises(SystemExit) as exit_:
        mutate.main()
    assert exit_.value.code == 1
    out = capsys.readouterr().out
    assert "| confidence | 2 | 1 | 50.0 % | 0 | 1 | NO |" in out and "| results | 1 | 1 | 100.0 % | 0 | 0 | yes |" in out
    assert f"  {m}1" in out and f'[confidence."{m}1"]' in draft.read_text()
    # the same survivor named: every module passes, exit 0
    (tmp_path / "eq.toml").write_text(draft.read_text().replace('why = ""', 'why = "equivalent"'))
    monkeypatch.setattr(sys, "argv", ["mutate.py", "confidence", "results",
                                      "--equivalents", str(tmp_path / "eq.toml")])
    mutate.main()
    assert "| confidence | 2 | 1 | 50.0 % | 1 | 0 | yes |" in capsys.readouterr().out


def test_the_committed_equivalents_name_real_modules_and_say_why():
    entries = mutate.load_equivalents()
    for module, mutants in entries.items():
        dotted = mutate.MODULES[module].path[: -len(".py")].replace("/", ".")
        for name, entry in mutants.items():
            assert name.startswith(dotted + ".") and "__mutmut_" in name, name
            assert entry["why"].strip() and entry["change"].strip(), name  # no drafts committed
