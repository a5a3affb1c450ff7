"""The policy zoo: one weights-only checkpoint per (protocol, arch) under ``results/zoo/``."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .protocols import ARCHS
from .runs import load_runs


def write_zoo(out: Path, protocols: Sequence[str] = ("fast", "paper")) -> list[Path]:
    """One weights-only checkpoint per (protocol, arch): the lowest finished seed's best.pt."""
    from memnav_rl.trainers.checkpoint import load_policy, save_checkpoint

    written = []
    for r in load_runs(out, protocols):
        if r.name not in ARCHS or r.path is None:
            continue
        target = Path(out) / "zoo" / f"{r.protocol}_{r.name}.pt"
        best = r.path / "checkpoints" / "best.pt"
        if target.exists() or not best.is_file():
            continue
        policy, _ = load_policy(best)
        save_checkpoint(target, policy, None, {"model": dict(policy.config), "study": r.status.get("overrides")},
                        {"frames": int(r.status.get("frames", 0)), "seed": r.seed})
        written.append(target)
    return written
