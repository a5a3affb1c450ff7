"""Which interp cul-de-sacs each SE(2) run misses, over many tables (docs/se2.md, "Where
the memory nets miss").

    python recipes/se2_misses.py results/se2_lattice results/se2_lattice_noise03 ...
    python recipes/se2_misses.py --archs lstm dnc --docs docs/se2.md results/se2_lattice*

For each table directory given (``se2_table.py --out``) and each arch, the runs found
there (``<arch>_seed<seed>/eval_interp.json``, greedy, 50 interp cul-de-sacs): how many
solve all of them, how many miss a length-3 U, how many miss a longer one, and the lengths
each seed missed. The last rows pool the directories per arch. A run is one seed of one setting;
with asynchronous collection a seed names a run, not a result, so the pooled share of
runs that miss a length is the figure that estimates how often a run of these settings
misses it.
"""

from __future__ import annotations

import argparse
import re
import shlex
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "recipes"))
import se2_table  # noqa: E402  (the page's markers)

from memnav_rl.evaluation import SE2EvalResult  # noqa: E402

_RUN = re.compile(r"^(?P<arch>[a-z_]+)_seed(?P<seed>\d+)$")


def run_misses(out: Path, arch: str) -> dict[int, list[int]]:
    """``{seed: sorted lengths of the interp cul-de-sacs the run failed}`` for every run of
    ``arch`` under ``out`` whose ``eval_interp.json`` is there."""
    found = {}
    for run in sorted(Path(out).iterdir()):
        match = _RUN.match(run.name)
        if not (match and match["arch"] == arch and (run / "eval_interp.json").is_file()):
            continue
        episodes = SE2EvalResult.from_json(run / "eval_interp.json").episodes
        found[int(match["seed"])] = sorted({int(e["length"]) for e in episodes
                                            if e["kind"] == "cul_de_sac" and not e["success"]})
    return dict(sorted(found.items()))


def _shown(path: Path) -> str:
    path = Path(path).absolute()
    try:
        return path.relative_to(REPO).as_posix()
    except ValueError:
        return path.name


def _lengths(missed: list[int]) -> str:
    return ", ".join(map(str, missed)) if missed else "–"


def misses_table(outs: list[Path], archs: list[str]) -> str:
    """The Markdown table: one row per directory and arch with runs (the runs solving
    every map, those missing length 3, those missing any other length, and each seed's
    missed lengths), then one pooled row per arch.

    A length-3 miss is counted apart: it is the one interp length whose expert strategy
    no training length shows (docs/se2.md, "The length-3 U")."""
    rows = [(out, arch, run_misses(out, arch)) for arch in archs for out in outs]
    rows = [r for r in rows if r[2]]
    if not rows:
        raise SystemExit(f"se2_misses.py: no runs of {archs} under {[str(o) for o in outs]}")
    lines = ["| Table | Arch | Seeds | Runs solving all | Runs missing length 3 | "
             "Runs missing a longer U | Lengths missed, per seed |",
             "|---|---|---|---|---|---|---|"]

    def counts(runs: list[list[int]]) -> list[str]:
        n = len(runs)
        return [f"{sum(1 for m in runs if not m)} of {n}", f"{sum(1 for m in runs if 3 in m)} of {n}",
                f"{sum(1 for m in runs if any(x > 3 for x in m))} of {n}"]

    for out, arch, runs in rows:
        per_seed = "; ".join(f"{seed}: {_lengths(m)}" for seed, m in runs.items())
        lines.append("| " + " | ".join([f"`{_shown(out)}`", arch.upper(), ", ".join(map(str, runs)),
                                        *counts(list(runs.values())), per_seed]) + " |")
    for arch in archs:
        pooled = [m for _, a, runs in rows if a == arch for m in runs.values()]
        if pooled:
            lines.append("| " + " | ".join(["**all of the above**", arch.upper(), "–",
                                            *counts(pooled), "–"]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("outs", nargs="+", type=Path, metavar="DIR",
                        help="se2_table.py --out directories")
    parser.add_argument("--archs", nargs="+", default=["ff", "lstm", "dnc"],
                        choices=["ff", "lstm", "dnc", "dnc_reg"])
    parser.add_argument("--docs", type=Path, default=None, help="rewrite the table in this page")
    parser.add_argument("--marker", default="se2-misses", help="the page's markers")
    args = parser.parse_args(argv)
    for out in args.outs:
        if not out.is_dir():
            parser.error(f"no such table directory: {out}")
    command = "python recipes/se2_misses.py " + shlex.join(
        ["--archs", *args.archs, *[_shown(o) for o in args.outs]])
    text = (misses_table(args.outs, args.archs)
            + "\n\nGreedy, the 50 interp cul-de-sacs per run (lengths 3–19 odd), from each"
            " run's committed `eval_interp.json`; a run misses a length when it fails any of"
            " that length's maps."
            f" Generated by `{command}`.")
    se2_table.publish(text, args.docs, args.marker)


if __name__ == "__main__":
    main()
