"""The reproduction study as data: protocols, the runs they hold, where each run writes.

A *run* is one training of ``recipes/dagger_dnc.py`` (Hydra overrides), then the evaluation
of its selected checkpoint on the paper's test sets and its VC estimate. Runs are named
``<protocol>/<name>/seed<k>`` and write under ``results/`` in that layout:

    results/<protocol>/<name>/seed<k>/
        run.json          status, overrides, frames, wall times, hardware, code version
        logs/scalars/     the trainer's CSV logs (validation success against frames, ...)
        episodes.csv      one row per (test set, draw, map): the selected checkpoint's episodes
        vc.csv            Table II rows (radius, eta_est, margin, nSV, training error per action)
        pca.csv           the features' PCA (seed 0 of each arch only)
        policy.pt         the selected policy: weights (float32) and config, no optimizer;
                          ``load_policy`` reads it. Written once, committed.
        measures.csv      every generalization measure of the policy (``measure`` writes it
                          from policy.pt alone, so it can be recomputed from the committed files)
        checkpoints/      best.pt, last.pt (not committed)

A run is *done* when its status says so and its ``policy.pt`` exists: a run finished before
runs kept their policy is redone from scratch (its folder is cleared first).

The study of every run with its policy, at one code version, was made under ``results/next/``
while it ran, beside the earlier study, and then replaced it in ``results/``; the earlier one
(fewer seeds, no policies kept) lies in ``results/earlier/``, which the report compares with.
Each run's ``run.json`` names the commit it ran on; to go on with the same code version, run
from a worktree of that commit (``git worktree add ../study <commit>``) with ``--out`` pointing
at this checkout's ``results``.

Some runs of one protocol are the same training as a run of another (the same arch, seed
and effective settings): ``reg_sweep``'s point at the front door's lambda, ``confirm`` and
``beyond``'s GRU are runs of ``fast``. Such a run is an *alias*: it is trained once, under
its canonical key, and its folder is a relative symbolic link to the canonical one, so each
protocol's tables read it where they always did and the pooled analysis counts it once.

``best.pt`` is selected by greedy validation on every second map of the *training* set
(``env.val_maps=train``, ``env.val_stride=2``): no test map is ever looked at before the
final evaluation.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

ARCHS = ("ff", "lstm", "dnc", "dnc_reg")
# Beyond the paper (reported apart, never mixed into the paper's tables).
BEYOND_ARCHS = ("gru", "transformer", "lru")
# The fast protocol's archs: the paper's four and the GRU (a second gated memory for the
# pooled analysis of the generalization measures).
FAST_ARCHS = (*ARCHS, "gru")
FAST_SEEDS = tuple(range(10))
PAPER_SEEDS = tuple(range(5))

# The L2 normalisation kept for the paper protocol's lambda = 0.1 (settled by the reg_norm
# protocol: see docs/reproduction.md, "The regularization question").
PAPER_L2_NORM = "mean"
# Under the mean normalisation lambda = 0.1 is a light penalty (lambda / |group| per theta^2,
# |group| ~ 212k for dnc_reg): the fast default's lambda = 1e-3 under the sum is lambda ~ 212
# under the mean. The sweep spans four decades from the paper's 0.1 up past that.
L2_SWEEP = (0.1, 1.0, 10.0, 100.0, 1000.0)
NORMS = ("sum", "half_sum", "mean", "decoupled")
# The fast protocol's dnc_reg penalty in the runs made before runs kept their policy:
# the front door's default then. The sweep moved the default to lambda = 10 under the mean;
# fast's dnc_reg now runs at the front door's default (read from its config).
FAST_DNC_REG_L2 = ("loss.l2_lambda=0.001", "loss.l2_norm=sum")
# The sweep picked dnc_reg's default from seeds 0-2 by their extrapolation success, so
# that figure is optimistic; the confirm protocol reads the default on fresh seeds (fast's
# dnc_reg runs of those seeds).
CONFIRM_SEEDS = (3, 4, 5, 6, 7)

# The front door's settings every committed run trained with, pinned in each run's
# overrides so that the study's protocols stay what they were when the front door's defaults
# move (its envs per worker, validation maps and learning rate did, after the study: see
# docs/training.md, "Time to a trained policy"). The paper preset sets its own learning rate
# and keeps it constant.
STUDY_PINS = ("env.envs_per_worker=16", "env.val_stride=2")
FAST_PINS = (*STUDY_PINS, "optim.lr=0.001", "optim.decay=null")

# Evaluation: every selected checkpoint on three draws of each test set (seeds of the set
# generator), so that no finding rests on one draw of 100 or 202 maps.
TEST_SETS = ("interp", "extrap")
TEST_DRAWS = (0, 1, 2)
VC_EPISODES = 100


@dataclasses.dataclass(frozen=True)
class Run:
    """One training run of the study and its evaluation."""

    protocol: str
    name: str  # arch, or arch-variant ("dnc_reg-l2=1e-02", "dnc_reg-mean")
    arch: str
    seed: int
    overrides: tuple[str, ...]
    frames: int  # planned training frames
    variant: dict = dataclasses.field(default_factory=dict, compare=False, hash=False)
    alias_of: str | None = None  # the key of the run that trains it (see the module doc)

    @property
    def key(self) -> str:
        return f"{self.protocol}/{self.name}/seed{self.seed}"

    def dir(self, out: Path) -> Path:
        return Path(out) / self.protocol / self.name / f"seed{self.seed}"

    def cost(self) -> float:
        """Relative compute (frames weighted by the arch's measured cost per frame)."""
        per_frame = {"ff": 0.45, "lstm": 0.7, "dnc": 1.0, "dnc_reg": 1.0, "gru": 0.7,
                     "transformer": 1.5, "lru": 0.8}[self.arch]
        if self.alias_of is not None:
            return 0.0  # trained under its canonical key
        return self.frames * per_frame + 60_000  # + evaluation and VC


def _fast(arch: str, seed: int, extra: Sequence[str] = (), name: str | None = None,
          protocol: str = "fast", variant: dict | None = None, alias_of: str | None = None) -> Run:
    overrides = (f"model.arch={arch}", f"env.seed={seed}", *FAST_PINS, *extra)
    return Run(protocol, name or arch, arch, seed, overrides, 300_000, variant or {}, alias_of)


def _fast_key(arch: str, seed: int) -> str:
    return f"fast/{arch}/seed{seed}"


def _paper(arch: str, seed: int, frames: int = 1_000_000) -> Run:
    overrides = (
        "preset=paper",
        f"model.arch={arch}",
        f"env.seed={seed}",
        f"collector.total_frames={frames}",
        "logger.validate_every=100000",
        f"loss.l2_norm={PAPER_L2_NORM}",
        *STUDY_PINS,
    )
    return Run("paper", arch, arch, seed, overrides, frames, {"l2_norm": PAPER_L2_NORM})


def _lam(value: float) -> str:
    return f"{value:.0e}"


def protocol_runs(protocol: str) -> list[Run]:
    """Every run of ``protocol``, seeds outermost (a partial study covers every arch)."""
    if protocol == "fast":  # every arch at the front door's defaults of the study (FAST_PINS)
        return [_fast(a, s) for s in FAST_SEEDS for a in FAST_ARCHS]
    if protocol == "paper":
        return [_paper(a, s) for s in PAPER_SEEDS for a in ARCHS]
    if protocol == "beyond":  # the fast protocol for the memories the paper did not have
        return [_fast(a, s, protocol="beyond", alias_of=_fast_key(a, s) if a in FAST_ARCHS else None)
                for s in range(3) for a in BEYOND_ARCHS]
    if protocol == "reg_norm":
        runs = []
        for norm in NORMS:
            extra = ("loss.l2_lambda=0.1", f"loss.l2_norm={norm}")
            runs.append(_fast("dnc_reg", 0, extra, f"dnc_reg-{norm}", protocol,
                              {"l2_norm": norm, "l2_lambda": 0.1}))
        return runs
    if protocol in ("reg_sweep", "lstm_reg"):
        arch = "dnc_reg" if protocol == "reg_sweep" else "lstm"
        group = () if arch == "dnc_reg" else ("loss.l2_group=lstm",)
        runs = []
        for s in range(3):
            for lam in L2_SWEEP:
                extra = (f"loss.l2_lambda={lam}", f"loss.l2_norm={PAPER_L2_NORM}", *group)
                # dnc_reg at the front door's default is fast's dnc_reg run of that seed
                same = arch == "dnc_reg" and (lam, PAPER_L2_NORM) == default_l2()
                runs.append(_fast(arch, s, extra, f"{arch}-l2={_lam(lam)}", protocol,
                                  {"l2_lambda": lam, "l2_norm": PAPER_L2_NORM},
                                  _fast_key("dnc_reg", s) if same else None))
        return runs
    if protocol == "confirm":  # the front door's dnc_reg default on seeds the sweep never saw
        lam, norm = default_l2()
        extra = (f"loss.l2_lambda={lam}", f"loss.l2_norm={norm}")
        return [_fast("dnc_reg", s, extra, f"dnc_reg-l2={_lam(lam)}-{norm}", protocol,
                      {"l2_lambda": lam, "l2_norm": norm}, _fast_key("dnc_reg", s)) for s in CONFIRM_SEEDS]
    raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")


def default_l2() -> tuple[float, str]:
    """The front door's L2 default (``loss.l2_lambda``, ``loss.l2_norm``) as
    ``recipes/config/dagger_dnc.yaml`` has it."""
    import yaml

    # this module lives in recipes/study/; the front door's config in recipes/config/
    loss = yaml.safe_load((Path(__file__).parents[1] / "config" / "dagger_dnc.yaml").read_text())["loss"]
    return float(loss["l2_lambda"]), str(loss["l2_norm"])


PROTOCOLS = ("fast", "paper", "reg_norm", "reg_sweep", "lstm_reg", "beyond", "confirm")


def plan(
    protocols: Iterable[str],
    archs: Iterable[str] | None = None,
    seeds: Iterable[int] | None = None,
) -> list[Run]:
    """The runs of ``protocols``, optionally only some archs and seeds."""
    archs = None if archs is None else set(archs)
    seeds = None if seeds is None else set(seeds)
    bad = sorted(set(archs or ()) - set(ARCHS) - set(BEYOND_ARCHS))
    if bad:
        raise ValueError(f"archs must come from {ARCHS + BEYOND_ARCHS}, got {bad}")
    runs = []
    for protocol in protocols:
        for run in protocol_runs(protocol):
            if (archs is None or run.arch in archs) and (seeds is None or run.seed in seeds):
                runs.append(run)
    # An alias needs its canonical run: it joins the plan (once, before the first alias).
    planned = {r.key for r in runs}
    out = []
    for run in runs:
        if run.alias_of is not None and run.alias_of not in planned:
            out.append(run_by_key(run.alias_of))
            planned.add(run.alias_of)
        out.append(run)
    # Canonical runs first, so that each alias finds its run trained.
    return [r for r in out if r.alias_of is None] + [r for r in out if r.alias_of is not None]


def run_by_key(key: str) -> Run:
    """The run named ``<protocol>/<name>/seed<k>``; ``KeyError`` if the study has none."""
    protocol = key.split("/", 1)[0]
    if protocol not in PROTOCOLS:
        raise KeyError(f"no protocol {protocol!r} in run key {key!r}; protocols: {PROTOCOLS}")
    for run in protocol_runs(protocol):
        if run.key == key:
            return run
    raise KeyError(f"no run {key!r} in the study")


POLICY_FILE = "policy.pt"
MEASURES_FILE = "measures.csv"


def is_done(run: Run, out: Path) -> bool:
    """The run finished (status ``done``) and kept its policy (``policy.pt``)."""
    return read_status(run, out).get("state") == "done" and (run.dir(out) / POLICY_FILE).is_file()


def read_status(run: Run, out: Path) -> dict:
    """The run's ``run.json`` (``{}`` before it starts)."""
    path = run.dir(out) / "run.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError:
        return {}  # a run killed while writing: it redoes its status


def hydra_value(value: object) -> str:
    """A Hydra override value that is read back verbatim (a run name such as
    ``dnc_reg-l2=1e+02`` breaks the unquoted grammar): single-quoted, each ``'`` escaped,
    and the backslashes doubled only where Hydra reads them as escapes (before a quote or
    at the end)."""
    text = re.sub(r"(\\+)(?='|$)", lambda m: m.group(1) * 2, str(value))
    return "'" + text.replace("'", "\\'") + "'"
