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
