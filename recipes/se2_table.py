"""The SE(2) table of docs/se2.md: short ``env=se2`` DAgger runs of FF, LSTM and DNC on
cul-de-sacs, each evaluated on the interpolation set's cul-de-sacs, its parallel walls and
the extrapolation set's cul-de-sacs (does memory help the velocity-actuated robot as it
helps the grid robot?).

    python recipes/se2_table.py                          # 3 archs x 3 seeds, then the table
    python recipes/se2_table.py --seeds 0 --archs ff lstm
    python recipes/se2_table.py --report-only            # the table from the runs on disk
    python recipes/se2_table.py --docs docs/se2.md       # also rewrite the table in the page
    python recipes/se2_table.py --expert lattice         # taught by SE2LatticeExpert

Each run is ``recipes/dagger_dnc.py env=se2`` with the overrides printed before it starts
(:func:`run_overrides`), under ``--out/<arch>_seed<seed>``; its final evaluation writes
``eval_interp.json`` there (:class:`~memnav_rl.evaluation.SE2EvalResult`). A run whose
JSON exists is not repeated. ``--expert`` picks the teacher (``env.expert``): ``pursuit``
(``SE2Expert``, the default, so that the committed pursuit tables regenerate as they were)
or ``lattice`` (``SE2LatticeExpert``, planning in the primitives: the one DAgger learns
from, docs/se2.md). Each finished run's ``checkpoints/best.pt`` is then evaluated greedily
on every other set of ``--sets`` (:data:`SETS`, :func:`set_eval`) into
``eval_interp_parallel_walls.json`` and ``eval_extrap_cul_de_sac.json`` beside
``eval_interp.json``; a JSON already there is kept, so an interrupted table resumes. The
table first gives the success per set (the extrapolation set with 95 % intervals, over
seeds and over the pooled episodes) and a sentence per target of the issue's table
(:data:`TARGETS`), then each set in detail. The detail gives, per arch, the mean over seeds and each
seed's figure: success, collision and time-out rates, the path-length ratio against the
expert's own path and the time to goal (over successful episodes), and the agreement
with the expert on the policy's own trajectories. The page's table lies between the
markers ``<!-- se2-table:start -->`` and ``<!-- se2-table:end -->`` (``--marker`` names
others, for a second table). ``--zoo DIR`` writes ``DIR/se2_<arch>.pt``, the weights of
each arch's lowest finished seed (:func:`write_zoo`).

``--pictures DIR`` does none of that (no run, no table): it evaluates the zoo's
checkpoints (``--from-zoo``, default ``results/zoo``) greedily on the 50 interp
cul-de-sacs, draws per arch the episodes :func:`pick_episodes` names into ``DIR``
(:func:`draw_pictures`), and counts the episodes that end in a two-step cycle, beside the
time-outs without collision of the pure-pursuit-taught runs under ``--before`` (default
``results/se2_both_300k``), whose checkpoints are not kept: an upper bound on their cycles
(:func:`cycle_rows`). It writes ``DIR/cycles.csv`` and ``DIR/cycles.md`` and, with
``--docs``, the table between the page's ``se2-cycles`` markers:

    python recipes/se2_table.py --pictures results/se2_lattice_noise03/pictures --docs docs/se2.md
"""

from __future__ import annotations

import argparse
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECIPE = REPO / "recipes" / "dagger_dnc.py"
sys.path.insert(0, str(REPO))

sys.path.insert(0, str(REPO / "recipes"))
import study  # noqa: E402  (hydra_value)

from memnav_rl.evaluation import (  # noqa: E402
    TWO_STEP_CYCLE_STEPS,
    SE2EvalResult,
    seed_interval,
    wilson_interval,
)
from memnav_rl.trainers import NOISE_ON  # noqa: E402

ARCHS = ("ff", "lstm", "dnc")
#: ``--expert``: the teacher of the runs (``env.expert``; recipes/se2_utils.py's EXPERTS).
#: ``pursuit`` stays the default, so that the committed tables regenerate as they were.
EXPERTS = ("pursuit", "lattice")
#: ``--head``: the continuous policy's head (``env.continuous_head``; docs/se2.md).
HEADS = ("gaussian", "mixture", "anchored")
START, END = "<!-- se2-table:start -->", "<!-- se2-table:end -->"


def markers(name: str = "se2-table") -> tuple[str, str]:
    """The page markers a table named ``name`` lies between."""
    return f"<!-- {name}:start -->", f"<!-- {name}:end -->"


def check_expert(expert: str) -> str:
    """``expert``, checked against :data:`EXPERTS`; raises ``ValueError`` naming the value
    and the accepted ones.

    >>> check_expert("lattice")
    'lattice'
    """
    if expert not in EXPERTS:
        raise ValueError(f"expert must be one of {EXPERTS}, got {expert!r}")
    return expert


def run_overrides(arch: str, seed: int, frames: int, action: str, out: Path,
                  train_kind: str = "cul_de_sac", expert: str = "pursuit",
                  head: str = "gaussian", components: int | None = None,
                  start_offsets: list[int] | None = None,
                  window: int | None = None, noise: float | None = None,
                  noise_on: str | None = None, noise_to: float | None = None) -> list[str]:
    """The recipe's overrides of one run: SE(2) training maps of ``train_kind``
    (``"cul_de_sac"`` or ``"both"``), the teacher ``expert`` (``env.expert``: ``pursuit``
    or ``lattice``), for continuous actions the policy's ``head`` (``env.continuous_head``:
    ``gaussian`` or ``mixture``; ``components``: the mixture's K, ``env.components``, when
    given), the training maps' ``start_offsets`` (``env.start_offsets``, when given), the
    truncated-BPTT ``window`` (``collector.window``, when given), the acting policy's
    ``noise`` (``loss.noise``, when given) and where it acts (``noise_on``:
    ``loss.noise_on``, ``all`` or ``expert``, when given; ``noise_to``: the noise moves
    linearly from ``noise`` to it over the run's frames, ``loss.noise={start, end,
    frames}``), a short budget, beta
    1 -> 0 over the first half, validation on every 4th training map, evaluation on the interp cul-de-sacs."""
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    if head != "gaussian" and action != "continuous":
        raise ValueError(f"head {head!r} is a continuous head: it needs action 'continuous'")
    if components is not None and head != "mixture":
        raise ValueError(f"components (the mixture's K) needs head 'mixture', got {head!r}")
    if window is not None and window < 1:
        raise ValueError(f"window (collector.window) must be >= 1, got {window}")
    if noise is not None and not 0 <= noise <= 1:
        raise ValueError(f"noise (loss.noise) must be in [0, 1], got {noise}")
    if noise_to is not None and (noise is None or not 0 <= noise_to <= 1):
        raise ValueError(f"noise_to must be in [0, 1] and needs a noise, got {noise_to} "
                         f"with noise={noise}")
    if noise_on is not None and noise_on not in NOISE_ON:
        raise ValueError(f"noise_on (loss.noise_on) must be one of {NOISE_ON}, got {noise_on!r}")
    return [
        "env=se2",
        f"env.action={action}",
        *([f"env.continuous_head={head}"] if action == "continuous" else []),
        *([f"env.components={components}"] if components is not None else []),
        *([f"env.start_offsets=[{','.join(map(str, start_offsets))}]"] if start_offsets else []),
        f"env.expert={check_expert(expert)}",
        f"env.train_kind={'null' if train_kind == 'both' else train_kind}",
        "env.eval_kind=cul_de_sac",
        "env.envs_per_worker=8",
        "env.val_stride=4",
        f"env.seed={seed}",
        f"model.arch={arch}",
        f"collector.total_frames={frames}",
        *([f"collector.window={window}"] if window is not None else []),
        f"loss.beta.frames={frames // 2}",
        *([f"loss.noise={noise}"] if noise is not None and noise_to is None else []),
        *([f"loss.noise={{start:{noise},end:{noise_to},frames:{frames}}}"]
          if noise_to is not None else []),
        *([f"loss.noise_on={noise_on}"] if noise_on is not None else []),
        "optim.lr=2e-3",
        "optim.decay=null",  # constant, as the committed results/se2_* runs trained
        f"logger.validate_every={frames // 2}",
        "logger.progress_bar=false",
        f"logger.log_dir={study.hydra_value(out)}",
        f"logger.exp_name={arch}_seed{seed}",
        "eval.set=interp",
        f"hydra.run.dir={study.hydra_value(out / f'{arch}_seed{seed}' / 'hydra')}",
    ]


def _run(arch: str, seed: int, frames: int, action: str, out: Path, train_kind: str,
         expert: str = "pursuit", head: str = "gaussian", components: int | None = None,
         start_offsets: list[int] | None = None, window: int | None = None,
         noise: float | None = None, noise_on: str | None = None,
         noise_to: float | None = None) -> None:
    cmd = [sys.executable, str(RECIPE),
           *run_overrides(arch, seed, frames, action, out, train_kind, expert, head, components,
                          start_offsets, window, noise, noise_on, noise_to)]
    print(f"$ {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    log = out / f"{arch}_seed{seed}.log"
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as handle:
        done = subprocess.run(cmd, stdout=handle, stderr=subprocess.STDOUT, check=False,
                              env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if done.returncode != 0:
        raise SystemExit(f"se2_table.py: the {arch} seed {seed} run failed (exit "
                         f"{done.returncode}); see {log}")
    print(f"  done in {time.perf_counter() - t0:.0f} s", flush=True)


#: The test sets of the table: name -> (``se2_eval_set`` name, map kind). The first is the
#: run's own final evaluation (``eval.set=interp``, ``env.eval_kind=cul_de_sac``, written
#: as ``eval_interp.json`` by the recipe); each other is evaluated afterwards on the run's
#: ``checkpoints/best.pt`` (:func:`set_eval`) into ``eval_<name>.json``.
SETS = {
    "interp_cul_de_sac": ("interp", "cul_de_sac"),
    "interp_parallel_walls": ("interp", "parallel_walls"),
    "extrap_cul_de_sac": ("extrap", "cul_de_sac"),
}
#: The column heads of :data:`SETS`.
SET_TITLES = {
    "interp_cul_de_sac": "Interp cul-de-sacs",
    "interp_parallel_walls": "Interp parallel walls",
    "extrap_cul_de_sac": "Extrap cul-de-sacs",
}
#: The issue's greedy success targets, in %: (arch, set) -> (threshold, per seed or mean).
TARGETS = {
    ("lstm", "interp_cul_de_sac"): (95.0, "each seed"),
    ("dnc", "interp_cul_de_sac"): (95.0, "each seed"),
    ("ff", "interp_parallel_walls"): (95.0, "mean"),
    ("lstm", "interp_parallel_walls"): (95.0, "mean"),
    ("dnc", "interp_parallel_walls"): (95.0, "mean"),
}
#: The issue's targets of continuous actions with the mixture head (the primitives' above).
MIXTURE_TARGETS = {
    ("lstm", "interp_cul_de_sac"): (85.0, "mean"),
    ("lstm", "interp_parallel_walls"): (90.0, "mean"),
}


def eval_file(name: str) -> str:
    """The JSON a run's evaluation on the set ``name`` (:data:`SETS`) is written to.

    >>> eval_file("interp_cul_de_sac"), eval_file("extrap_cul_de_sac")
    ('eval_interp.json', 'eval_extrap_cul_de_sac.json')
    """
    if name not in SETS:
        raise ValueError(f"set name must be one of {tuple(SETS)}, got {name!r}")
    return "eval_interp.json" if name == "interp_cul_de_sac" else f"eval_{name}.json"


def set_env(env_cfg: dict, name: str) -> tuple[dict, str]:
    """The run's ``env`` section with ``eval_kind`` set to the map kind of the set ``name``,
    and the ``se2_eval_set`` name: the arguments of ``se2_utils.make_evaluator``.

    >>> set_env({"name": "se2", "eval_kind": "cul_de_sac"}, "interp_parallel_walls")
    ({'name': 'se2', 'eval_kind': 'parallel_walls'}, 'interp')
    """
    eval_file(name)  # checks the name
    set_name, kind = SETS[name]
    return {**env_cfg, "eval_kind": kind}, set_name


def set_eval(run_dir: Path, names: list[str]) -> list[Path]:
    """Evaluate a finished run's ``checkpoints/best.pt`` greedily on each set of ``names``
    (those other than the run's own ``interp_cul_de_sac``) with ``se2_utils.make_evaluator``,
    as the recipe's final evaluation does, into ``run_dir/eval_<name>.json``; a JSON already
    there is kept. The policy, its ``env`` section and its arch come from the checkpoint.
    A run without its ``best.pt`` is left as it is. Returns the JSONs written or found."""
    paths = {n: run_dir / eval_file(n) for n in names if n != "interp_cul_de_sac"}
    missing = [n for n, p in paths.items() if not p.is_file()]
    best = run_dir / "checkpoints" / "best.pt"
    if missing and best.is_file():
        import se2_utils

        from memnav_rl.trainers import load_policy

        # the checkpoint's own config (the recipe stores the whole run config in it), so
        # that a committed best.pt alone is enough, without the run's hydra folder
        policy, cfg = load_policy(best)
        for name in missing:
            t0 = time.perf_counter()
            env_cfg, set_name = set_env(cfg["env"], name)
            evaluate = se2_utils.make_evaluator(env_cfg, set_name)
            evaluate(policy, label=cfg["model"]["arch"]).to_json(paths[name])
            print(f"  {run_dir.name} on {name}: {time.perf_counter() - t0:.0f} s", flush=True)
    return [p for p in paths.values() if p.is_file()]


SAMPLED = "eval_interp_sampled{draw}.json"


def sampled_eval(run_dir: Path, draws: int) -> list[Path]:
    """Evaluate a finished run's ``best.pt`` ``draws`` times with sampled actions
    (sample seeds ``0 .. draws-1``) on the maps of its greedy evaluation; each draw is
    written to ``run_dir/eval_interp_sampled<k>.json``, and one already there is kept."""
    import se2_utils
    import yaml

    from memnav_rl.trainers import load_policy

    paths = [run_dir / SAMPLED.format(draw=k) for k in range(draws)]
    if all(p.is_file() for p in paths):
        return paths
    cfg = yaml.safe_load((run_dir / "hydra" / ".hydra" / "config.yaml").read_text())
    policy, _ = load_policy(run_dir / "checkpoints" / "best.pt")
    evaluate = se2_utils.make_evaluator(cfg["env"], cfg["eval"]["set"])  # env.eval_kind's maps
    for k, path in enumerate(paths):
        if not path.is_file():
            evaluate(policy, label=cfg["model"]["arch"], exploration="sampled", sample_seed=k).to_json(path)
    return paths


def _fmt(values: list[float], scale: float, digits: int) -> str:
    vals = [v for v in values if not math.isnan(v)]
    if not vals:
        return "–"
    mean = sum(vals) / len(vals)
    each = ", ".join("–" if math.isnan(v) else f"{scale * v:.{digits}f}" for v in values)
    return f"{scale * mean:.{digits}f} ({each})" if len(values) > 1 else f"{scale * mean:.{digits}f}"


def _sampled_success(run_dir: Path) -> float:
    """Mean success over the sampled draws found in ``run_dir`` (NaN without any)."""
    found = sorted(run_dir.glob(SAMPLED.format(draw="*")))
    rates = [SE2EvalResult.from_json(p).summary()["success"] for p in found]
    return sum(rates) / len(rates) if rates else math.nan


def _mean_success(out: Path, arch: str, seeds: list[int], sampled: bool) -> float:
    rates = []
    for s in seeds:
        run_dir = out / f"{arch}_seed{s}"
        if (run_dir / "eval_interp.json").is_file():
            rates.append(_sampled_success(run_dir) if sampled
                         else SE2EvalResult.from_json(run_dir / "eval_interp.json").summary()["success"])
    rates = [r for r in rates if not math.isnan(r)]
    return sum(rates) / len(rates) if rates else math.nan


def _versus_ff(out: Path, archs: list[str], seeds: list[int], draws: int) -> str:
    """Whether each memory arch's mean success over seeds is above the FF's (greedy, and
    sampled with ``draws``): the question the table answers."""
    if "ff" not in archs:
        return ""
    parts = []
    for mode in ("greedy", "sampled") if draws else ("greedy",):
        ff = _mean_success(out, "ff", seeds, mode == "sampled")
        if math.isnan(ff):
            return ""
        found = []
        for arch in (a for a in archs if a != "ff"):
            mean = _mean_success(out, arch, seeds, mode == "sampled")
            if not math.isnan(mean):
                found.append(f"{arch.upper()} {100 * mean:.1f} % ({'above' if mean > ff else 'not above'} the FF)")
        if found:
            parts.append(f"{mode}: FF {100 * ff:.1f} %, " + ", ".join(found))
    return ("Mean success over seeds, " + "; ".join(parts) + ".") if parts else ""


def _detail_lines(out: Path, archs: list[str], seeds: list[int], file: str,
                  draws: int = 0) -> tuple[list[str], int]:
    """Per arch, the rows of the runs' ``file`` (mean over seeds, each seed in brackets):
    success, collision, time-out, path ratio, time to goal, agreement; and the episodes
    per run (0 without any run)."""
    lines, n = [], 0
    for arch in archs:
        found = [(s, out / f"{arch}_seed{s}" / file) for s in seeds]
        results = [(s, SE2EvalResult.from_json(p)) for s, p in found if p.is_file()]
        if not results:
            continue
        n = len(results[0][1])
        rows = [r.summary() for _, r in results]

        def col(key: str, rows: list[dict] = rows) -> list[float]:
            return [row[key] for row in rows]

        lines.append(
            f"| {arch.upper()} | "
            f"{', '.join(str(s) for s, _ in results)} | "
            f"{_fmt(col('success'), 100, 1)} | {_fmt(col('collision'), 100, 1)} | "
            f"{_fmt(col('truncated'), 100, 1)} | {_fmt(col('path_ratio'), 1, 2)} | "
            f"{_fmt(col('time_to_goal'), 1, 1)} | {_fmt(col('agreement'), 100, 1)} |"
            + (f" {_fmt([_sampled_success(out / f'{arch}_seed{s}') for s, _ in results], 100, 1)} |"
               if draws else "")
        )
    return lines, n


DETAIL_HEAD = ("| Arch | Seeds | Success % | Collision % | Time-out % | Path ratio | "
               "Time to goal (s) | Agreement % |")
DETAIL_RULE = "|---|---|---|---|---|---|---|---|"


def set_successes(out: Path, arch: str, seeds: list[int], name: str) -> dict[int, SE2EvalResult]:
    """``{seed: result}`` of the runs of ``arch`` whose evaluation on the set ``name`` is on
    disk."""
    paths = {s: out / f"{arch}_seed{s}" / eval_file(name) for s in seeds}
    return {s: SE2EvalResult.from_json(p) for s, p in paths.items() if p.is_file()}


def intervals(results: list[SE2EvalResult]) -> tuple[tuple[float, float], tuple[float, float]]:
    """Two 95 % intervals of a success rate, in %, from one result per seed: Student's t
    over the seeds' rates (``seed_interval``, clipped to [0, 100]; NaN with fewer than two
    seeds) and Wilson over the seeds' episodes pooled (``wilson_interval``).

    >>> ep = lambda ok: {"kind": "cul_de_sac", "success": ok}
    >>> r = [SE2EvalResult([ep(True), ep(False)], 400, "primitives"),
    ...      SE2EvalResult([ep(True), ep(True)], 400, "primitives")]
    >>> (low, high), (wl, wh) = intervals(r)
    >>> round(low, 1), high, round(wl, 1), round(wh, 1)  # 75 ± 12.706 · 35.36 / √2; 3 of 4
    (0.0, 100.0, 30.1, 95.4)
    """
    rates = [100 * sum(bool(e["success"]) for e in r.episodes) / len(r) for r in results if len(r)]
    _, low, high = seed_interval(rates, bounds=(0.0, 100.0))
    wins = sum(int(e["success"]) for r in results for e in r.episodes)
    trials = sum(len(r) for r in results)
    wl, wh = wilson_interval(wins, trials) if trials else (math.nan, math.nan)
    return (low, high), (100 * wl, 100 * wh)


def _interval(pair: tuple[float, float]) -> str:
    return "–" if any(math.isnan(v) for v in pair) else f"[{pair[0]:.1f}, {pair[1]:.1f}]"


def target_lines(out: Path, archs: list[str], seeds: list[int], names: list[str],
                 targets: dict | None = None) -> list[str]:
    """One sentence per target of ``targets`` (default :data:`TARGETS`) among ``archs``
    and ``names``: met or missed, and by how many points (each seed's rate, or the mean
    over seeds)."""
    lines = []
    for (arch, name), (threshold, rule) in (TARGETS if targets is None else targets).items():
        if arch not in archs or name not in names:
            continue
        found = set_successes(out, arch, seeds, name)
        what = f"{arch.upper()} on the {SET_TITLES[name].lower()} (≥ {threshold:.0f} % {'on each seed' if rule == 'each seed' else 'mean over seeds'})"
        if not found:
            lines.append(f"{what}: not measured (no run on disk).")
            continue
        rates = {s: 100 * r.summary()["success"] for s, r in found.items()}
        partial = ("" if len(found) == len(seeds) else
                   f"; only seed{'s' if len(found) > 1 else ''} {', '.join(map(str, found))} of "
                   f"{', '.join(map(str, seeds))} on disk")
        if rule == "each seed":
            short = {s: threshold - v for s, v in rates.items() if v < threshold}
            verdict = ("met: " + ", ".join(f"seed {s} {v:.1f} %" for s, v in rates.items())
                       if not short else
                       "missed: " + ", ".join(f"seed {s} {rates[s]:.1f} % ({d:.1f} points short)"
                                              for s, d in short.items()))
        else:
            mean = sum(rates.values()) / len(rates)
            verdict = (f"met: {mean:.1f} %" if mean >= threshold
                       else f"missed: {mean:.1f} % ({threshold - mean:.1f} points short)")
        lines.append(f"{what}: {verdict}{partial}.")
    return lines


def sets_table(out: Path, archs: list[str], seeds: list[int], names: list[str],
               targets: dict | None = None) -> str:
    """The Markdown table of greedy success per set of ``names`` (one column each: mean
    over seeds, each seed in brackets; an ``extrap`` set also gets its two 95 % intervals,
    :func:`intervals`), then one sentence per target (:func:`target_lines`)."""
    extrap = [n for n in names if SETS[n][0] == "extrap"]
    head = "| Arch | Seeds | " + " | ".join(f"{SET_TITLES[n]} success %" for n in names) + " |"
    for n in extrap:
        head += (f" {SET_TITLES[n]}: 95 % interval over seeds (t) | "
                 f"{SET_TITLES[n]}: 95 % interval, pooled episodes (Wilson) |")
    lines = [head, "|" + "---|" * (2 + len(names) + 2 * len(extrap))]
    for arch in archs:
        per_set = {n: set_successes(out, arch, seeds, n) for n in names}
        have = sorted({s for found in per_set.values() for s in found})
        if not have:
            continue
        cells = [_fmt([100 * per_set[n][s].summary()["success"] if s in per_set[n] else math.nan
                       for s in have], 1, 1) for n in names]
        for n in extrap:
            seed_ci, pooled = intervals(list(per_set[n].values()))
            cells += [_interval(seed_ci), _interval(pooled)]
        lines.append(f"| {arch.upper()} | {', '.join(map(str, have))} | " + " | ".join(cells) + " |")
    targets = target_lines(out, archs, seeds, names, targets)
    return "\n".join(lines) + ("\n\nTargets (greedy success):\n\n" + "\n".join(f"- {t}" for t in targets)
                              if targets else "")


def table(out: Path, archs: list[str], seeds: list[int], frames: int, action: str,
          train_kind: str = "cul_de_sac", draws: int = 0, expert: str = "pursuit",
          names: list[str] | tuple[str, ...] = ("interp_cul_de_sac",),
          head: str = "gaussian", components: int | None = None,
          start_offsets: list[int] | None = None, window: int | None = None,
          noise: float | None = None, noise_on: str | None = None,
          noise_to: float | None = None) -> str:
    """The Markdown table of the runs found under ``out``; with ``draws``, a column of the
    success with sampled actions (mean over that many draws per run). With more ``names``
    than the runs' own ``interp_cul_de_sac`` (:data:`SETS`), first the success per set
    (:func:`sets_table`), then the interp cul-de-sacs in detail, then each other set's."""
    names = list(names)
    header, rule = DETAIL_HEAD, DETAIL_RULE
    if draws:
        header, rule = header + f" Success %, sampled ({draws} draws) |", rule + "---|"
    rows, n = _detail_lines(out, archs, seeds, "eval_interp.json", draws)
    lines = [header, rule, *rows]
    verdict = _versus_ff(out, archs, seeds, draws)
    default_sets = names == list(SETS)
    command = (
        f"`python recipes/se2_table.py --seeds {' '.join(map(str, seeds))} --frames {frames}"
        f"{'' if action == 'primitives' else ' --action ' + action}"
        f"{'' if head == 'gaussian' else ' --head ' + head}"
        f"{'' if components is None else ' --components ' + str(components)}"
        f"{' --start-offsets ' + ' '.join(map(str, start_offsets)) if start_offsets else ''}"
        f"{'' if window is None else ' --window ' + str(window)}"
        f"{'' if noise is None else ' --noise ' + str(noise)}"
        f"{'' if noise_to is None else ' --noise-to ' + str(noise_to)}"
        f"{'' if noise_on is None else ' --noise-on ' + noise_on}"
        f"{'' if train_kind == 'cul_de_sac' else ' --train-kind ' + train_kind}"
        f"{'' if expert == 'pursuit' else ' --expert ' + expert}"
        f"{' --sampled ' + str(draws) if draws else ''}"
        f"{'' if names == ['interp_cul_de_sac'] or default_sets else ' --sets ' + ' '.join(names)}`"
    )
    teacher = "" if expert == "pursuit" else f", taught by the {expert} expert"
    note = (
        (f"\n\n{verdict}" if verdict else "")
        + f"\n\n{n} interp cul-de-sacs per run, greedy{' (and sampled: each action drawn from the policy, sample seeds 0..' + str(draws - 1) + ')' if draws else ''}, {action} actions; {frames:,} training "
        f"frames per run on the {'cul-de-sac' if train_kind == 'cul_de_sac' else 'train'} "
        f"maps{teacher}; mean over seeds, each seed's figure in brackets. Generated by "
        + command + "."
    )
    text = "\n".join(lines) + note
    others = [name for name in names if name != "interp_cul_de_sac"]
    if not others:
        return text
    parts = [sets_table(out, archs, seeds, names, MIXTURE_TARGETS if head in ("mixture", "anchored") else None),
             f"Each set in detail. {SET_TITLES['interp_cul_de_sac']} (the runs' own "
             f"evaluation):", text]
    for name in others:
        rows, count = _detail_lines(out, archs, seeds, eval_file(name))
        parts += [f"{SET_TITLES[name]} ({count} maps per run, greedy, "
                  f"{SET_SPECS_NOTE[SETS[name][0]]}):",
                  "\n".join([DETAIL_HEAD, DETAIL_RULE, *rows])]
    parts.append(
        "Success, collision and time-out as shares of each run's episodes; path ratio (over "
        "the pure-pursuit `SE2Expert`'s own path on the map) and time to goal over the "
        "successful episodes; agreement with `SE2Expert`'s labels (the evaluation's "
        "reference, whichever expert taught the run). Intervals: Student's t over the "
        "seeds' success rates (`seed_interval`, clipped to [0, 100]), and Wilson over all "
        "the seeds' episodes pooled (`wilson_interval`), which counts the episodes but not "
        "the spread between seeds.")
    return "\n\n".join(parts)


#: How each test set's step limit reads in the table's notes.
SET_SPECS_NOTE = {"interp": "400-step limit", "extrap": "1500-step limit"}


def write_zoo(out: Path, zoo: Path, archs: list[str], seeds: list[int]) -> list[Path]:
    """One weights-only checkpoint per arch, ``zoo/se2_<arch>.pt``, from the ``best.pt`` of
    the lowest of ``seeds`` whose run is finished (its ``eval_interp.json`` on disk); its
    config keeps the ``model`` section (``load_policy``) and the run's ``env`` section (the
    action interface and ``SE2NavEnv`` settings that ``recipes/evaluate.py`` scores it
    with) and, as ``"source"``, the run's directory relative to the repository (``None``
    for a run outside it: a committed file names no machine's path). A zoo file already
    there is replaced. Returns the files written."""
    from memnav_rl.trainers.checkpoint import load_checkpoint, load_policy, save_checkpoint

    written = []
    for arch in archs:
        for seed in sorted(seeds):
            run_dir = out / f"{arch}_seed{seed}"
            best = run_dir / "checkpoints" / "best.pt"
            if not ((run_dir / "eval_interp.json").is_file() and best.is_file()):
                continue
            policy, config = load_policy(best)
            counters = dict(load_checkpoint(best)["counters"])
            target = Path(zoo) / f"se2_{arch}.pt"
            save_checkpoint(target, policy, None,
                            {"model": dict(policy.config), "env": config["env"],
                             "source": repo_relative(run_dir)},
                            {**counters, "seed": seed})
            written.append(target)
            break
    return written


def outcome(episode: dict) -> str:
    """How an episode row ended: ``"success"``, ``"collision"``, ``"cycle"`` (a time-out in
    a two-step cycle) or ``"time-out"`` (``plots.SE2_OUTCOMES``).

    >>> outcome({"success": False, "collision": False, "cycle": True})
    'cycle'
    """
    if episode["success"]:
        return "success"
    if episode["collision"]:
        return "collision"
    return "cycle" if episode.get("cycle") is True else "time-out"


def pick_episodes(result: SE2EvalResult) -> list[int]:
    """The episodes of ``result`` to draw: the longest U it solved, then, if it failed any,
    the longest U it failed (equal lengths: the lowest index).

    >>> rows = [{"length": n, "success": ok} for n, ok in [(3, False), (9, True), (9, True),
    ...                                                      (5, False), (7, True)]]
    >>> pick_episodes(SE2EvalResult(rows, 400, "primitives"))
    [1, 3]
    """
    picks = []
    for solved in (True, False):
        found = [(-e["length"], i) for i, e in enumerate(result.episodes)
                 if bool(e["success"]) == solved]
        if found:
            picks.append(min(found)[1])
    return picks


#: The set the pictures and the cycle counts are made on (:data:`SETS`).
PICTURE_SET = "interp_cul_de_sac"


def zoo_results(zoo: Path, archs: list[str]) -> dict[str, SE2EvalResult]:
    """Each arch's zoo checkpoint ``zoo/se2_<arch>.pt`` (``load_policy``), evaluated greedily
    on :data:`PICTURE_SET` with ``se2_utils.make_evaluator`` and the checkpoint's ``env``
    section, as the run's own final evaluation was, the run's seed in ``extra["seed"]``;
    archs without a checkpoint are left out."""
    import se2_utils

    from memnav_rl.trainers import load_policy
    from memnav_rl.trainers.checkpoint import load_checkpoint

    results = {}
    for arch in archs:
        path = Path(zoo) / f"se2_{arch}.pt"
        if not path.is_file():
            continue
        policy, cfg = load_policy(path)
        env_cfg, set_name = set_env(cfg["env"], PICTURE_SET)
        result = se2_utils.make_evaluator(env_cfg, set_name)(policy, label=arch)
        result.extra["seed"] = load_checkpoint(path)["counters"].get("seed")  # the run's seed
        results[arch] = result
    return results


def draw_pictures(results: dict[str, SE2EvalResult], out: Path) -> list[Path]:
    """One PNG per episode of :func:`pick_episodes`, per arch, into ``out``
    (``plots.plot_se2_trajectory``), named ``<arch>_interp_<index>_cul_de_sac_L<length>_
    <orientation>deg_<outcome>.png``. ``results`` must come from ``evaluate_se2`` (with
    trajectories) on :data:`PICTURE_SET`'s maps, in order."""
    import se2_utils

    from memnav_rl.evaluation.plots import plot_se2_trajectory

    set_name, kind = SETS[PICTURE_SET]
    maps = se2_utils.maps_of(set_name, kind)
    written = []
    for arch, result in results.items():
        if len(result.trajectories) != len(maps):
            raise ValueError(f"results[{arch!r}] must hold the {len(maps)} trajectories of "
                             f"{PICTURE_SET}, got {len(result.trajectories)}")
        for i in pick_episodes(result):
            e, spec = result.episodes[i], maps[i]
            how = outcome(e)
            name = (f"{arch}_interp_{i:03d}_cul_de_sac_L{spec.length}_{spec.orientation}deg_"
                    f"{how}.png")
            title = (f"{arch.upper()} (zoo) — interp cul-de-sac L={spec.length}, "
                     f"{spec.orientation}°: {how}, {e['steps']} steps "
                     f"(expert {e['expert_steps']})")
            written.append(plot_se2_trajectory(spec, result.trajectories[i], Path(out) / name,
                                               how, title))
    return written


def cycle_rows(after: dict[str, SE2EvalResult], before: Path, archs: list[str],
               seeds: list[int]) -> list[dict]:
    """One row per run: ``teacher`` (``"lattice"``: the zoo's ``after`` results;
    ``"pursuit"``: the runs ``before/<arch>_seed<seed>/eval_interp.json``), ``arch``,
    ``seed``, ``episodes``, ``timeouts``: time-outs without collision, and ``cycles``: the
    episodes ending in a two-step cycle where the rows say (``None`` for JSON written
    before the ``"cycle"`` field: then ``timeouts`` is an upper bound on them, since a
    cycle is a time-out without collision)."""
    rows = []

    def row(teacher: str, arch: str, seed: object, result: SE2EvalResult) -> dict:
        eps = result.episodes
        flags = [e.get("cycle") for e in eps]
        known = all(isinstance(f, bool) for f in flags)
        return {"teacher": teacher, "arch": arch, "seed": seed, "episodes": len(eps),
                "timeouts": sum(bool(e["truncated"]) and not bool(e["collision"]) for e in eps),
                "cycles": sum(flags) if known else None}

    for arch in archs:
        for seed, result in set_successes(before, arch, seeds, PICTURE_SET).items():
            rows.append(row("pursuit", arch, seed, result))
        if arch in after:
            rows.append(row("lattice", arch, after[arch].extra.get("seed"), after[arch]))
    return rows


def repo_relative(path: Path) -> str | None:
    """``path`` relative to the repository, as POSIX text, or ``None`` outside it: what a
    committed page or file may name (no machine's paths)."""
    path = Path(path).absolute()
    return path.relative_to(REPO).as_posix() if path.is_relative_to(REPO) else None


def _shown(path: Path) -> str:
    """``path`` relative to the repository where it lies inside it (no machine paths in
    the page; :func:`repo_relative`), else as given, absolute, so a command stays one to run."""
    return repo_relative(path) or str(Path(path).absolute())


def cycles_table(rows: list[dict], archs: list[str], before: Path, pictures: list[Path],
                 command: str, page_dir: Path | None = None) -> str:
    """The Markdown of :func:`cycle_rows`: per arch, the pure-pursuit runs' time-outs
    without collision (summed over their seeds, each seed in brackets: an upper bound on
    their cycles) beside the zoo's episodes that end in a two-step cycle; then what the
    numbers are, the pictures drawn (shown as images linked relative to ``page_dir``, the
    folder of the page the text goes to; without it, only named), and the ``command`` that
    generated it."""
    head = ("| Arch | Before: pure-pursuit teacher, seeds | Before: time-outs without "
            "collision (upper bound on the cycles) | After: lattice teacher (zoo), seed | "
            "After: episodes ending in a two-step cycle | After: time-outs without collision |")
    lines = [head, "|---|---|---|---|---|---|"]
    for arch in archs:
        old = [r for r in rows if r["arch"] == arch and r["teacher"] == "pursuit"]
        new = [r for r in rows if r["arch"] == arch and r["teacher"] == "lattice"]
        if not (old or new):
            continue
        if old:
            each = ", ".join(str(r["timeouts"]) for r in old)
            bound = (f"{sum(r['timeouts'] for r in old)} of {sum(r['episodes'] for r in old)}"
                     + (f" ({each})" if len(old) > 1 else ""))
            if all(r["cycles"] is not None for r in old):  # newer JSON: the exact count too
                bound += f"; cycles: {sum(r['cycles'] for r in old)}"
            seeds = ", ".join(str(r["seed"]) for r in old)
        else:
            bound, seeds = "–", "–"
        if new:
            (z,) = new
            after = (f"{z['cycles']} of {z['episodes']}", f"{z['timeouts']} of {z['episodes']}",
                     str(z["seed"]))
        else:
            after = ("–", "–", "–")
        lines.append(f"| {arch.upper()} | {seeds} | {bound} | {after[2]} | {after[0]} | "
                     f"{after[1]} |")
    note = (
        f"Greedy, {SET_TITLES[PICTURE_SET].lower()} (50 maps, 400-step limit) per run. "
        f"Before: the committed evaluations under `{_shown(before)}` (runs taught by the "
        "pure-pursuit `SE2Expert`), whose checkpoints were not kept, so their cycles cannot "
        "be counted again; an episode that ends in a two-step cycle is a time-out without "
        "collision, so those time-outs are an upper bound on the cycles, not a count. "
        "After: the zoo's checkpoints (`results/zoo/se2_<arch>.pt`, taught by "
        "`SE2LatticeExpert`) evaluated again, each episode checked with "
        "`ends_in_two_step_cycle` (timed out, its last "
        f"{TWO_STEP_CYCLE_STEPS} primitives alternating between two).")
    drawn = "Pictures (one per arch of the longest U it solved, and of the longest it " \
            "failed, if any): " + ", ".join(f"`{_shown(p)}`" for p in pictures) + "."
    if page_dir is not None and pictures:
        drawn += "\n\n" + " ".join(
            f"![{Path(p).stem}]({Path(os.path.relpath(Path(p).absolute(), Path(page_dir).absolute())).as_posix()})"
            for p in pictures)
    return "\n".join(lines) + f"\n\n{note}\n\n{drawn}\n\nGenerated by `{command}`."


def pictures_and_cycles(out: Path, zoo: Path, before: Path, archs: list[str],
                        seeds: list[int], command: str, page: Path | None = None) -> str:
    """The ``--pictures`` job: :func:`zoo_results`, :func:`draw_pictures` into ``out``,
    :func:`cycle_rows` into ``out/cycles.csv`` and :func:`cycles_table` into
    ``out/cycles.md``; returns the table, its images linked from ``page``'s folder (or
    ``out``)."""
    from memnav_rl.evaluation import write_rows_csv

    after = zoo_results(zoo, archs)
    if not after:
        raise SystemExit(f"se2_table.py: no zoo checkpoint se2_<arch>.pt for {archs} in {zoo}")
    drawn = draw_pictures(after, out)
    rows = cycle_rows(after, before, archs, seeds)
    write_rows_csv(rows, Path(out) / "cycles.csv",
                   ["teacher", "arch", "seed", "episodes", "timeouts", "cycles"])
    (Path(out) / "cycles.md").write_text(cycles_table(rows, archs, before, drawn, command, out)
                                         + "\n")
    return cycles_table(rows, archs, before, drawn, command,
                        out if page is None else Path(page).parent)


def publish(text: str, docs: Path | None, marker: str) -> None:
    """Print ``text``; with ``docs``, also write it between that page's ``marker`` markers
    (:func:`markers`). The SE(2) recipes' tables all end this way."""
    print(text)
    if docs is not None:
        _write_docs(docs, text, marker)
        print(f"\nwrote the table into {docs}")


def _write_docs(path: Path, text: str, name: str = "se2-table") -> None:
    start, end = markers(name)
    page = path.read_text()
    if start not in page or end not in page:
        raise SystemExit(f"se2_table.py: {path} has no {start} ... {end} markers")
    head, rest = page.split(start, 1)
    _, tail = rest.split(end, 1)
    path.write_text(f"{head}{start}\n{text}\n{end}{tail}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--archs", nargs="+", default=list(ARCHS), choices=["ff", "lstm", "dnc", "dnc_reg"])
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--frames", type=int, default=30000, help="training frames per run")
    parser.add_argument("--action", default="primitives", choices=["primitives", "continuous"])
    parser.add_argument("--head", default="gaussian", choices=list(HEADS),
                        help="--action continuous: the policy's head (env.continuous_head); "
                             "mixture, anchored: the issue's continuous targets")
    parser.add_argument("--start-offsets", type=int, nargs="+", default=None,
                        help="each training map once per start offset (env.start_offsets)")
    parser.add_argument("--window", type=int, default=None,
                        help="the truncated-BPTT window, steps per learner per update "
                             "(collector.window; default the config's 5)")
    parser.add_argument("--noise", type=float, default=None,
                        help="the probability per step that the acting action is a uniform "
                             "random one (loss.noise; default the config's 0)")
    parser.add_argument("--noise-to", type=float, default=None, metavar="P",
                        help="the noise moves linearly from --noise to P over the run's "
                             "frames (loss.noise={start, end, frames})")
    parser.add_argument("--noise-on", default=None, choices=list(NOISE_ON),
                        help="where --noise acts (loss.noise_on): all, any acting step "
                             "(the config's default), or expert, only the steps the expert "
                             "was to act (DART's form)")
    parser.add_argument("--components", type=int, default=None,
                        help="--head mixture: the mixture's K (env.components; default the "
                             "config's)")
    parser.add_argument("--train-kind", default="cul_de_sac", choices=["cul_de_sac", "both"],
                        help="training maps: the cul-de-sacs only, or both kinds")
    parser.add_argument("--expert", default="pursuit", choices=list(EXPERTS),
                        help="the teacher (env.expert): pursuit (SE2Expert) or lattice "
                             "(SE2LatticeExpert, which plans in the primitives)")
    parser.add_argument("--out", type=Path, default=REPO / "results" / "se2")
    parser.add_argument("--report-only", action="store_true", help="no training: the table only")
    parser.add_argument("--sampled", type=int, default=0, metavar="DRAWS",
                        help="also evaluate each run's best.pt DRAWS times with sampled actions "
                             "(a greedy primitive policy can lock into a turn-left/turn-right cycle)")
    parser.add_argument("--sets", nargs="+", default=list(SETS), choices=list(SETS),
                        help="the test sets of the table (default: all); each beyond the runs' "
                             "own interp_cul_de_sac is evaluated on each finished run's best.pt")
    parser.add_argument("--zoo", type=Path, default=None, metavar="DIR",
                        help="also write DIR/se2_<arch>.pt: the weights of the lowest seed's best.pt")
    parser.add_argument("--docs", type=Path, default=None, help="rewrite the table in this page")
    parser.add_argument("--marker", default=None,
                        help="the page's markers: <!-- MARKER:start --> ... <!-- MARKER:end --> "
                             "(default: se2-table; se2-cycles with --pictures)")
    parser.add_argument("--pictures", type=Path, default=None, metavar="DIR",
                        help="instead of runs and the table: draw the zoo's interp cul-de-sac "
                             "episodes into DIR and count the greedy two-step cycles, before "
                             "(--before) and after (--from-zoo)")
    parser.add_argument("--from-zoo", type=Path, default=REPO / "results" / "zoo", metavar="DIR",
                        help="--pictures: the zoo read (se2_<arch>.pt)")
    parser.add_argument("--before", type=Path, default=REPO / "results" / "se2_both_300k",
                        metavar="DIR", help="--pictures: the pure-pursuit-taught runs whose "
                                            "time-outs bound their cycles")
    args = parser.parse_args(argv)
    if args.pictures is not None:
        command = ("python recipes/se2_table.py --pictures "
                   + shlex.join([_shown(args.pictures)]
                                + ([] if args.archs == list(ARCHS) else ["--archs", *args.archs])
                                + ([] if args.seeds == [0, 1, 2]
                                   else ["--seeds", *map(str, args.seeds)])
                                + ([] if args.before.absolute() == REPO / "results" / "se2_both_300k"
                                   else ["--before", _shown(args.before)])
                                + ([] if args.from_zoo.absolute() == REPO / "results" / "zoo"
                                   else ["--from-zoo", _shown(args.from_zoo)])))
        text = pictures_and_cycles(args.pictures, args.from_zoo, args.before, args.archs,
                                   args.seeds, command, args.docs)
        publish(text, args.docs, args.marker or "se2-cycles")
        return
    args.marker = args.marker or "se2-table"
    if args.head != "gaussian" and args.action != "continuous":
        parser.error(f"--head {args.head} is a continuous head: add --action continuous")
    if args.components is not None and (args.head != "mixture" or args.components < 1):
        parser.error(f"--components must be >= 1 and needs --head mixture, got {args.components}")
    if args.window is not None and args.window < 1:
        parser.error(f"--window must be >= 1, got {args.window}")
    if args.noise is not None and not 0 <= args.noise <= 1:
        parser.error(f"--noise must be in [0, 1], got {args.noise}")
    if args.noise_to is not None and (args.noise is None or not 0 <= args.noise_to <= 1):
        parser.error(f"--noise-to must be in [0, 1] and needs --noise, got {args.noise_to}")
    if args.noise_on is not None and not args.noise:
        parser.error(f"--noise-on {args.noise_on} needs a --noise above 0")
    if args.frames < 160:
        parser.error(f"--frames must be >= 160 (two windows of 8 learners x 5 steps x 2 workers), got {args.frames}")
    out = args.out.absolute()
    if not args.report_only:
        for seed in args.seeds:
            for arch in args.archs:
                if not (out / f"{arch}_seed{seed}" / "eval_interp.json").is_file():
                    _run(arch, seed, args.frames, args.action, out, args.train_kind, args.expert,
                         args.head, args.components, args.start_offsets, args.window, args.noise,
                         args.noise_on, args.noise_to)
    if args.sampled < 0:
        parser.error(f"--sampled must be >= 0, got {args.sampled}")
    sets = [n for n in SETS if n in args.sets]  # the table's order, whatever the command's
    if "interp_cul_de_sac" not in sets:
        parser.error(f"--sets must include interp_cul_de_sac (the runs' own evaluation), got {args.sets}")
    for seed in args.seeds:
        for arch in args.archs:
            run_dir = out / f"{arch}_seed{seed}"
            if (run_dir / "eval_interp.json").is_file():
                set_eval(run_dir, sets)
    if args.sampled:
        for seed in args.seeds:
            for arch in args.archs:
                run_dir = out / f"{arch}_seed{seed}"
                if (run_dir / "eval_interp.json").is_file():
                    sampled_eval(run_dir, args.sampled)
    text = table(out, args.archs, args.seeds, args.frames, args.action, args.train_kind,
                 args.sampled, args.expert, sets, args.head, args.components, args.start_offsets,
                 args.window, args.noise, args.noise_on, args.noise_to)
    (out / "table.md").write_text(text + "\n")
    publish(text, args.docs, args.marker)
    if args.zoo is not None:
        for path in write_zoo(out, args.zoo, args.archs, args.seeds):
            print(f"wrote {path}")


if __name__ == "__main__":
    main()
