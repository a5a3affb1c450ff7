"""Mutation testing of the modules that compute reported numbers (``make mutate``).

Each module of :data:`MODULES` is mutated with mutmut, one module at a time, and every
mutant is run against that module's own test files only, so one module takes minutes,
not the hours of the whole suite. The score per module and the surviving mutants are
printed at the end; a surviving mutant is either a missing test or an equivalent mutant
(one that cannot change any result), and either way it is worth a look.

    python tools/mutate.py                        # every module of MODULES
    python tools/mutate.py confidence se2_eval    # only these (names of MODULES)
    python tools/mutate.py confidence --show      # also print each survivor's diff
    python tools/mutate.py --list                 # the modules and their tests

mutmut reads its settings from the ``[tool.mutmut]`` table of the ``pyproject.toml`` in
the folder it runs in, and mutates a copy of the sources there (its ``mutants/`` folder).
So for each module this script builds a scratch project ``mutants/<name>/`` (a copy of
the package, the tests, recipes and benchmarks, and a ``pyproject.toml`` whose
``[tool.mutmut]`` table is the repository's plus ``only_mutate`` = the module and the test
selection = its tests) and runs ``mutmut run`` there. Each run starts from a fresh copy,
so the working tree's current code and tests are what is measured. ``mutants/`` is
ignored by git.

A module is added by one entry in :data:`MODULES`: its path, its test files, and
optionally the classes or functions to mutate (the others in the file are left alone)
and a pytest ``-k`` expression that leaves out slow tests of other concerns.

A survivor that was read and found equivalent (it cannot change any result) is named in
``tools/equivalent_mutants.toml`` with the change it makes and why it is equivalent. A
module passes when at least 90 % of its mutants are killed or every survivor is named
there; the script exits 1 when a module does not pass. An entry whose mutant now makes a
different change (the source moved, mutmut renumbered) counts as unexplained until it
is read again. ``--draft FILE`` writes an entry per unexplained survivor, its ``why``
left empty to be filled in (an empty ``why`` names nothing).

    python tools/mutate.py rollout --draft rollout-draft.toml
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python 3.10: the toml package, which mutmut itself requires there
    import toml as tomllib

ROOT = Path(__file__).resolve().parents[1]
SCRATCH = ROOT / "mutants"
# What a scratch project holds besides pyproject.toml (the tests import recipes/ and
# benchmarks/ by path).
COPIED = ("memnav_rl", "tests", "recipes", "benchmarks")


@dataclass(frozen=True)
class Module:
    """One module under mutation: its tests, and optionally which of its names to mutate."""

    path: str
    tests: tuple[str, ...]
    names: tuple[str, ...] = ()  # classes / functions to mutate; () = the whole file
    deselect: str | None = None  # pytest -k expression applied to the tests


#: The modules whose numbers the paper's tables and our report print.
MODULES: dict[str, Module] = {
    # The expert on all 202 extrapolation maps and the untrained DNC (a numba compile) are
    # left out: minutes per surviving mutant, and the interpolation set and the LSTM run
    # the same code.
    "metrics": Module(
        "memnav_rl/evaluation/metrics.py",
        ("tests/test_metrics.py",),
        deselect="not extrapolation_set and not (untrained_recurrent and dnc)",
    ),
    "results": Module("memnav_rl/evaluation/results.py", ("tests/test_results.py",)),
    "confidence": Module("memnav_rl/evaluation/confidence.py", ("tests/test_confidence.py",)),
    "se2_eval": Module("memnav_rl/evaluation/se2_eval.py", ("tests/test_se2_eval.py",)),
    "rollout": Module("memnav_rl/_rollout.py", ("tests/test_rollout.py",)),
    # The VC estimate and the generalization measures of the study's report.
    "vc": Module("memnav_rl/evaluation/generalization/vc.py",
                 ("tests/test_vc.py", "tests/test_vc_normalize.py")),
    "measures": Module("memnav_rl/evaluation/generalization/measures.py",
                       ("tests/test_measures.py",)),
    "reparametrize": Module("memnav_rl/evaluation/generalization/reparametrize.py",
                            ("tests/test_reparametrize.py",)),
    # The trainer's validation only; the loop, signals and checkpoints are tested
    # elsewhere, and the multi-worker training tests (minutes each) are left out: the
    # tests of this class run in one process.
    "async_dagger": Module(
        "memnav_rl/trainers/async_dagger.py",
        ("tests/test_async_dagger.py",),
        names=("GreedyValidation",),
        deselect="not two_workers and not raising_worker and not sigint",
    ),
    "expert_mixing": Module(
        "memnav_rl/trainers/expert_mixing.py",
        ("tests/test_expert_mixing.py", "tests/test_async_dagger.py"),
        deselect="not two_workers and not raising_worker and not sigint",
    ),
}

#: The survivors read and found equivalent, per module: ``[module."mutant name"]`` with
#: ``change`` (the mutant's changed lines) and ``why``.
EQUIVALENTS = ROOT / "tools" / "equivalent_mutants.toml"
#: The share of killed mutants at which a module passes without naming its survivors.
TARGET = 0.9

_RESULT_LINE = re.compile(r"^\s+(\S+__mutmut_\d+): (.+)$")
# mutmut's statuses that count as a kill: a failing test, or one that hangs.
_KILLED = ("killed", "timeout", "caught by type check")


def _toml_value(value: object) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def _pyproject(module: Module) -> str:
    """The repository's pyproject.toml with [tool.mutmut] narrowed to ``module``."""
    text = (ROOT / "pyproject.toml").read_text()
    settings = dict(tomllib.loads(text).get("tool", {}).get("mutmut", {}))
    settings["only_mutate"] = [module.path]
    selection = list(module.tests)
    if module.deselect:
        selection += ["-k", module.deselect]
    settings["pytest_add_cli_args_test_selection"] = selection
    # drop the repository's own table (up to the next table header) and write ours
    text = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?(?=^\[|\Z)", "", text)
    table = "\n".join(f"{k} = {_toml_value(v)}" for k, v in settings.items())
    return f"{text.rstrip()}\n\n[tool.mutmut]\n{table}\n"


def _scratch(name: str, module: Module) -> Path:
    """A fresh scratch project for ``module`` under ``mutants/<name>``."""
    where = SCRATCH / name
    if where.exists():
        shutil.rmtree(where)
    where.mkdir(parents=True)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", ".pytest_cache", ".hypothesis")
    for part in COPIED:
        shutil.copytree(ROOT / part, where / part, ignore=ignore)
    (where / "pyproject.toml").write_text(_pyproject(module))
    return where


def _mutant_globs(module: Module) -> list[str]:
    """mutmut's names of the mutants of ``module.names`` (functions ``x_f``, methods ``xǁCǁm``)."""
    dotted = module.path[: -len(".py")].replace("/", ".")
    globs = []
    for name in module.names:
        globs += [f"{dotted}.x_{name}__mutmut_*", f"{dotted}.xǁ{name}ǁ*"]
    return globs


def _env() -> dict[str, str]:
    env = dict(os.environ)
    # the scratch copy must be the memnav_rl the tests import, not the working tree's
    env.pop("PYTHONPATH", None)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("HYPOTHESIS_PROFILE", "ci")
    return env


def change_of(diff: str) -> str:
    """The changed lines of a mutant's unified diff: the ``-`` and ``+`` lines of its hunks
    (not the file headers, the ``@@`` lines or the context), trailing blanks stripped."""
    lines, in_hunk = [], False
    for line in diff.splitlines():
        if line.startswith("@@"):
            in_hunk = True
        elif in_hunk and line[:1] in "+-":
            lines.append(line.rstrip())
    return "\n".join(lines)


def load_equivalents(path: Path = EQUIVALENTS) -> dict[str, dict[str, dict[str, str]]]:
    """The named equivalent mutants, ``{module: {mutant: {"change", "why"}}}``.

    Raises ``SystemExit`` naming the file and entry where a module is not in :data:`MODULES`
    or an entry lacks a ``change`` or a ``why`` string (an empty ``why`` is allowed: it is a
    draft, and names nothing).
    """
    if not path.is_file():
        return {}
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except Exception as err:  # tomllib.TOMLDecodeError, toml.TomlDecodeError
        raise SystemExit(f"{path}: not valid TOML ({err})") from err
    for module, entries in data.items():
        if module not in MODULES:
            raise SystemExit(f"{path}: [{module}] is not a module of MODULES {list(MODULES)}")
        if not isinstance(entries, dict):
            raise SystemExit(f"{path}: [{module}] must be a table of mutants")
        for mutant, entry in entries.items():
            if not isinstance(entry, dict) or not all(
                    isinstance(entry.get(k), str) for k in ("change", "why")):
                raise SystemExit(f"{path}: [{module}.\"{mutant}\"] needs a change and a why (strings)")
    return data


@dataclass
class Score:
    """One module's outcome: every mutant's status, and its survivors sorted by whether they
    are named equivalent (with a ``why``), or unexplained (unnamed, a draft, or a named
    entry whose change is no longer the mutant's)."""

    name: str
    total: int
    killed: int
    named: list[str]
    unexplained: list[str]
    stale: list[str]  # named, but the mutant now makes another change
    obsolete: list[str]  # named, but no longer a survivor (killed, or gone)

    @property
    def score(self) -> float:
        return self.killed / self.total if self.total else float("nan")

    @property
    def passes(self) -> bool:
        return self.total == 0 or self.score >= TARGET or not self.unexplained


def classify(name: str, statuses: dict[str, str], changes: dict[str, str],
             entries: dict[str, dict[str, str]]) -> Score:
    """Score one module from mutmut's ``statuses`` (mutant -> status), the survivors'
    ``changes`` (mutant -> :func:`change_of` its diff) and its named ``entries``."""
    survivors = sorted(k for k, v in statuses.items() if v not in _KILLED)
    named, unexplained, stale = [], [], []
    for mutant in survivors:
        entry = entries.get(mutant)
        if entry is None or not entry["why"].strip():
            unexplained.append(mutant)
        elif entry["change"].strip() != changes.get(mutant, "").strip():
            stale.append(mutant)
            unexplained.append(mutant)
        else:
            named.append(mutant)
    obsolete = sorted(set(entries) - set(survivors))
    return Score(name, len(statuses), len(statuses) - len(survivors), named, unexplained,
                 stale, obsolete)


def draft(scores: list[Score], changes: dict[str, str], entries: dict) -> str:
    """TOML entries for the unexplained survivors of ``scores``, ``why`` empty (a stale
    entry keeps its old ``why`` as a comment)."""
    out = []
    for s in scores:
        for mutant in s.unexplained:
            out.append(f'[{s.name}."{mutant}"]')
            old = entries.get(s.name, {}).get(mutant, {}).get("why", "")
            if old:
                out.append("# was: " + old.replace("\n", " "))
            out.append(f"change = {_toml_string(changes.get(mutant, ''))}")
            out.append('why = ""\n')
    return "\n".join(out)


def _toml_string(text: str) -> str:
    """``text`` as a TOML string: a multi-line literal one where it can be (the diff reads
    as it is; compared with its ends stripped), else a basic one with escapes."""
    if "'''" not in text:
        return f"'''\n{text}\n'''"
    escaped = text.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{escaped}"'


def run_module(name: str, module: Module, jobs: int,
               show: bool) -> tuple[dict[str, str], dict[str, str]]:
    """Mutate one module; returns mutmut's status per mutant and the change of each survivor."""
    where = _scratch(name, module)
    mutmut = [sys.executable, "-m", "mutmut"]
    cmd = [*mutmut, "run", "--max-children", str(jobs), *_mutant_globs(module)]
    print(f"\n=== {name}: {module.path} against {', '.join(module.tests)}", flush=True)
    done = subprocess.run(cmd, cwd=where, env=_env(), check=False)
    if done.returncode != 0:
        raise SystemExit(f"mutmut run failed for {name} (exit {done.returncode}); see above")
    listed = subprocess.run(
        [*mutmut, "results", "--all", "true"], cwd=where, env=_env(), check=True,
        capture_output=True, text=True,
    ).stdout
    statuses = {}
    for line in listed.splitlines():
        match = _RESULT_LINE.match(line)
        if match:
            statuses[match.group(1)] = match.group(2)
    keep = _mutant_globs(module)
    if keep:
        from fnmatch import fnmatchcase

        statuses = {k: v for k, v in statuses.items() if any(fnmatchcase(k, g) for g in keep)}
    changes = {}
    for key in sorted(k for k, v in statuses.items() if v not in _KILLED):
        diff = subprocess.run([*mutmut, "show", key], cwd=where, env=_env(), check=False,
                              capture_output=True, text=True).stdout
        if show:
            print(diff, flush=True)
        changes[key] = change_of(diff)
    return statuses, changes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", help=f"names of MODULES (default all: {', '.join(MODULES)})")
    parser.add_argument("--jobs", type=int, default=1, help="mutants tested at once (default 1)")
    parser.add_argument("--show", action="store_true", help="print each survivor's diff")
    parser.add_argument("--list", action="store_true", help="list the modules and their tests")
    parser.add_argument("--equivalents", type=Path, default=EQUIVALENTS,
                        help="the named equivalent mutants (default tools/equivalent_mutants.toml)")
    parser.add_argument("--draft", type=Path, default=None,
                        help="write an entry per unexplained survivor here, why left empty")
    args = parser.parse_args()
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        parser.error(f"unknown module(s) {unknown}; choose from {list(MODULES)}")
    chosen = args.modules or list(MODULES)
    if args.list:
        for name in chosen:
            m = MODULES[name]
            only = f" ({', '.join(m.names)})" if m.names else ""
            print(f"{name}: {m.path}{only} <- {', '.join(m.tests)}")
        return
    entries = load_equivalents(args.equivalents)
    scores, changes = [], {}
    for name in chosen:
        statuses, module_changes = run_module(name, MODULES[name], args.jobs, args.show)
        changes.update(module_changes)
        scores.append(classify(name, statuses, module_changes, entries.get(name, {})))
    print(report(scores, args.equivalents))
    if args.draft is not None:
        args.draft.write_text(draft(scores, changes, entries), encoding="utf-8")
        print(f"\nDraft entries for the unexplained survivors: {args.draft}")
    if not all(s.passes for s in scores):
        raise SystemExit(1)


def report(scores: list[Score], equivalents: Path = EQUIVALENTS) -> str:
    """The markdown table of ``scores`` and, per module, its unexplained survivors."""
    lines = ["", f"| module | mutants | killed | score | named equivalent | unexplained | "
             f"passes (≥ {TARGET:.0%} killed, or every survivor named) |",
             "|---|---|---|---|---|---|---|"]
    for s in scores:
        score = f"{100 * s.score:.1f} %" if s.total else "–"
        lines.append(f"| {s.name} | {s.total} | {s.killed} | {score} | {len(s.named)} | "
                     f"{len(s.unexplained)} | {'yes' if s.passes else 'NO'} |")
    for s in scores:
        if s.unexplained:
            lines.append(f"\nUnexplained survivors in {s.name} "
                         f"(cd mutants/{s.name} && python -m mutmut show NAME):")
            lines += [f"  {m}" + ("  (named, but its change differs: re-read)" if m in s.stale else "")
                      for m in s.unexplained]
        if s.obsolete:
            lines.append(f"\nNamed in {equivalents.name} but no longer surviving in {s.name}: "
                         + ", ".join(s.obsolete))
    return "\n".join(lines)

if __name__ == "__main__":
    main()
