"""Why imitation fails on SE(2): fit each arch to each expert's primitive labels on
expert-driven data only (no DAgger), then compare held-out label accuracy with closed-loop
success (docs/se2.md, "Why imitation fails: the diagnosis").

    python recipes/se2_diagnose.py                       # both experts x ff, lstm, dnc
    python recipes/se2_diagnose.py --experts lattice --archs lstm --updates 500
    python recipes/se2_diagnose.py --docs docs/se2.md    # also rewrite the table in the page

For each expert (``pursuit``: :class:`~memnav_rl.experts.SE2Expert`, whose label is the
primitive nearest its pure-pursuit arc; ``lattice``:
:class:`~memnav_rl.experts.SE2LatticeExpert`, which plans in the primitives):

1. The expert drives ``SE2NavEnv(action="primitives")`` on the training family's maps of
   both kinds, so its labels are the actions taken: ``--streams`` envs in parallel,
   ``--frames`` steps in all (episodes reset in place). The held-out data are the same
   expert's episodes on the training family's maps of other lengths (``--held-out-lengths``,
   all orientations, both kinds), with another env seed.
2. Each arch (``make_policy(arch, action="primitives")`` as the ``env=se2`` recipe builds it,
   ``recipes/se2_utils.py``) is fitted by plain supervised cross-entropy
   (:class:`~memnav_rl.objectives.DAggerLoss`, built by ``recipes/utils.py``'s ``make_loss``)
   on truncated-BPTT windows of ``--window`` steps. The windows run through the data in
   order, and each carries the previous window's final recurrent state, detached and
   packed as the trainers' window-state collector packs it. One update is one window of
   every stream.
3. Label accuracy is counted on the held-out episodes (and on the training data), the
   policy run through each stream from its first step, state carried, no truncation: what
   it would predict along the expert's own path. Only steps where the expert had a path
   count (``"expert_reachable"``), the loss's own rule.
4. Closed loop: :func:`~memnav_rl.evaluation.evaluate_se2`, greedy, on the first
   ``--eval-maps`` interp maps of each kind, with the recipe's SE(2) settings.

Label statistics per expert and data set: the share of steps whose label differs from the
previous step's, of A-B-A flips (the label at ``t`` equals that at ``t − 2`` and differs
from that at ``t − 1``), both within episodes, and the share of "straight" labels.

Outputs under ``--out`` (default ``results/se2_diagnose/``): ``diagnose.md`` (both tables,
the sizes and the command), ``fits.csv`` (one row per expert and arch), ``labels.csv`` (one
row per expert and data set) and ``closed_loop_<expert>_<arch>.json``
(:class:`~memnav_rl.evaluation.SE2EvalResult`). Every seed is set (one seed per fit).
"""

from __future__ import annotations

import argparse
import csv
import math
import shlex
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "recipes"))

import se2_table  # noqa: E402  (the page rewrite between markers)
import se2_utils  # noqa: E402  (the env=se2 recipe's builders)
import utils  # noqa: E402  (make_policy, make_loss, make_optimizer)
from torchrl.envs import TransformedEnv  # noqa: E402

from memnav_rl.envs import SE2NavEnv  # noqa: E402
from memnav_rl.envs.se2 import DEFAULT_PRIMITIVES  # noqa: E402
from memnav_rl.evaluation import SE2EvalResult, evaluate_se2, se2_eval_set  # noqa: E402
from memnav_rl.experts import SE2Expert, SE2ExpertPolicy, SE2LatticeExpert  # noqa: E402
from memnav_rl.modules import window_state_layout  # noqa: E402
from memnav_rl.modules.window_state import WINDOW_STATE_KEY  # noqa: E402

#: The experts compared, by name: the pure-pursuit one and the one planning in primitives.
EXPERTS: dict[str, Callable[[], nn.Module]] = {"pursuit": SE2Expert, "lattice": SE2LatticeExpert}
ARCHS = ("ff", "lstm", "dnc")
LABEL_KEY = "expert_primitive"
REACHABLE_KEY = "expert_reachable"
#: The primitive "straight" (full speed, no turn) among the env's default primitives.
STRAIGHT = [tuple(map(float, p)) for p in DEFAULT_PRIMITIVES].index((1.0, 0.0))
#: The env=se2 recipe's defaults (recipes/config/env/se2.yaml) plus the action interface.
ENV_CFG: dict[str, Any] = {"action": "primitives", "dt": 0.5, "v_max": 1.0,
                           "w_max": math.pi / 2, "robot_radius": 0.25, "goal_radius": 0.5,
                           "start_heading": "goal"}
MARKER = "se2-diagnose"
_KEEP = ("observation", "is_init", "action", LABEL_KEY, REACHABLE_KEY)


# ------------------------------------------------------------------ data
def split_maps(held_out_lengths: Sequence[int]) -> tuple[list, list]:
    """The training family's maps (both kinds, every orientation) split by obstacle length:
    ``(fit, held_out)``, the held-out ones those of ``held_out_lengths``."""
    maps = se2_utils.maps_of("train")
    held = set(int(n) for n in held_out_lengths)
    bad = held - {m.length for m in maps}
    if bad:
        raise ValueError(f"--held-out-lengths {sorted(bad)} are not lengths of the training "
                         f"family (accepted: {sorted({m.length for m in maps})})")
    return [m for m in maps if m.length not in held], [m for m in maps if m.length in held]


def collect(expert: str, maps: Sequence, frames: int, streams: int, seed: int,
            start_heading: str = "goal", max_steps: int = 400,
            sampling: str = "random") -> TensorDictBase:
    """Expert-driven data: ``streams`` envs, ``ceil(frames / streams)`` steps each.

    Returns a ``[streams, steps]`` TensorDict with ``"observation"`` ``[.., 146]``,
    ``"is_init"`` ``[.., 1]`` (an episode starts), ``"action"`` (the executed primitive),
    ``"expert_primitive"`` and ``"expert_reachable"`` ``[.., 1]``. The executed primitive is
    the label at every step (checked): the expert drives.
    """
    if expert not in EXPERTS:
        raise ValueError(f"expert must be one of {tuple(EXPERTS)}, got {expert!r}")
    kwargs = {**se2_utils.env_kwargs(ENV_CFG), "start_heading": start_heading}
    env = TransformedEnv(
        SE2NavEnv(list(maps), batch_size=[streams], max_steps=max_steps, action="primitives",
                  seed=seed, sampling=sampling, **kwargs),
        EXPERTS[expert](),
    )
    steps = -(-frames // streams)
    try:
        with torch.no_grad():
            td = env.rollout(steps, SE2ExpertPolicy("primitives"), break_when_any_done=False)
    finally:
        env.close()
    data = td.select(*_KEEP).clone()
    if not bool((data["action"] == data[LABEL_KEY]).all()):
        raise RuntimeError("the executed primitives differ from the expert's labels")
    return data


# ------------------------------------------------------------------ label statistics
def label_stats(labels: torch.Tensor, is_init: torch.Tensor,
                counted: torch.Tensor | None = None) -> dict[str, float]:
    """Label changes, A-B-A flips and "straight" labels of ``[S, N]`` label streams.

    ``is_init`` ``[S, N]`` marks each episode's first step; pairs and triples never span
    two episodes. ``counted`` ``[S, N]`` (default all) marks the steps that count (the
    expert had a path); a pair or triple counts when all its steps do.

    Returns ``steps``, ``pairs``, ``triples``, ``change`` (share of pairs ``(t − 1, t)``
    with ``l_t != l_{t−1}``), ``flip`` (share of triples with ``l_t == l_{t−2} !=
    l_{t−1}``) and ``straight`` (share of counted steps labelled "straight").

    >>> s = label_stats(torch.tensor([[0, 1, 0, 0]]), torch.tensor([[1, 0, 0, 0]]).bool())
    >>> s["change"], s["flip"], s["straight"]
    (0.6666666666666666, 0.5, 0.75)
    """
    labels = labels.reshape(labels.shape[0], -1)
    start = is_init.reshape(labels.shape).bool()
    ok = torch.ones_like(start) if counted is None else counted.reshape(labels.shape).bool()
    pair = ok[:, 1:] & ok[:, :-1] & ~start[:, 1:]
    change = (labels[:, 1:] != labels[:, :-1]) & pair
    triple = pair[:, 1:] & pair[:, :-1]
    flip = (labels[:, 2:] == labels[:, :-2]) & (labels[:, 2:] != labels[:, 1:-1]) & triple
    steps, pairs, triples = int(ok.sum()), int(pair.sum()), int(triple.sum())
    return {
        "steps": steps,
        "pairs": pairs,
        "triples": triples,
        "change": int(change.sum()) / max(pairs, 1),
        "flip": int(flip.sum()) / max(triples, 1),
        "straight": int(((labels == STRAIGHT) & ok).sum()) / max(steps, 1),
    }


# ------------------------------------------------------------------ fitting
def _zero_state(layout, batch: int) -> list[torch.Tensor]:
    return [torch.zeros(batch, *e.shape) for e in layout]


def _with_state(window: TensorDictBase, layout, state: list[torch.Tensor]) -> TensorDictBase:
    """``window`` ``[S, T]`` with ``state`` (each ``[S, *shape]``) as its packed
    window-start state, laid out as the trainers' window-state collector lays it out."""
    if not layout:
        return window
    streams, steps = window.batch_size
    flat = torch.cat([s.reshape(streams, -1) for s in state], dim=-1)
    width = -(-flat.shape[-1] // steps)
    flat = nn.functional.pad(flat, (0, width * steps - flat.shape[-1]))
    window = window.clone(False)
    window.set((WINDOW_STATE_KEY, "packed"), flat.reshape(streams, steps, width))
    window.set((WINDOW_STATE_KEY, "step"),
               torch.arange(steps, dtype=torch.int16).expand(streams, steps).clone())
    return window


class _Capture:
    """A forward hook keeping the policy's last output (its logits and ``"next"`` state)."""

    def __init__(self) -> None:
        self.out: TensorDictBase | None = None

    def __call__(self, module, args, out) -> None:
        self.out = out


def _final_state(out: TensorDictBase, layout) -> list[torch.Tensor]:
    """The recurrent state after a window's last step, detached (truncated BPTT)."""
    return [out.get(("next", *e.key))[:, -1].detach() for e in layout]


def fit(policy: nn.Module, data: TensorDictBase, updates: int, window: int = 5,
        lr: float = 1e-3, max_grad_norm: float = 1.0, progress: Any = None) -> list[float]:
    """Fit ``policy`` to ``data``'s labels by cross-entropy, ``updates`` Adam steps.

    Update ``u`` takes window ``u mod (N // window)`` of every stream of ``data``
    (``[S, N]``): the windows run through the data in order, epoch after epoch, each
    starting from the state the previous one ended in (zero at an epoch's start; the
    policy's own ``is_init`` rule resets it where an episode starts). Returns the loss of
    every update.
    """
    per_epoch = data.batch_size[1] // window
    if per_epoch < 1:
        raise ValueError(f"window={window} is longer than the data's {data.batch_size[1]} steps")
    loss, _, _ = utils.make_loss(policy, {}, "cross_entropy", LABEL_KEY)
    optim = utils.make_optimizer(policy, {"name": "adam", "lr": lr})
    layout = window_state_layout(policy)
    capture = _Capture()
    hook = policy.register_forward_hook(capture)
    losses: list[float] = []
    try:
        policy.train()
        for update in range(updates):
            k = update % per_epoch
            if k == 0:
                state = _zero_state(layout, data.batch_size[0])
            out = loss(_with_state(data[:, k * window : (k + 1) * window], layout, state))
            total = out["loss_objective"] + out["loss_l2"]
            optim.zero_grad()
            total.backward()
            nn.utils.clip_grad_norm_(policy.parameters(), max_grad_norm)
            optim.step()
            state = _final_state(capture.out, layout)
            losses.append(float(total.detach()))
            if progress is not None:
                progress.update(1)
    finally:
        hook.remove()
    return losses


def label_accuracy(policy: nn.Module, data: TensorDictBase, chunk: int = 50) -> tuple[int, int]:
    """``(correct, counted)``: steps of ``data`` (``[S, N]``) whose greedy primitive equals
    the label, among the steps that count (``"expert_reachable"``), the policy run through
    every stream from its first step with its state carried (no truncation)."""
    loss, _, _ = utils.make_loss(policy, {}, "cross_entropy", LABEL_KEY)
    layout = window_state_layout(policy)
    capture = _Capture()
    hook = policy.register_forward_hook(capture)
    state = _zero_state(layout, data.batch_size[0])
    correct = counted = 0
    was_training = policy.training
    policy.eval()
    try:
        with torch.no_grad():
            for t0 in range(0, data.batch_size[1], chunk):
                part = data[:, t0 : t0 + chunk]
                loss(_with_state(part, layout, state))
                valid = loss.valid_mask(part)
                hit = (capture.out.get("logits").argmax(-1) == part.get(LABEL_KEY)) & valid
                correct += int(hit.sum())
                counted += int(valid.sum())
                state = _final_state(capture.out, layout)
    finally:
        hook.remove()
        policy.train(was_training)
    return correct, counted


def build_policy(arch: str, hidden: int, seed: int) -> nn.Module:
    """``make_policy(arch, action="primitives", ...)`` as the ``env=se2`` recipe builds it,
    initialised from ``seed``."""
    torch.manual_seed(seed)
    return utils.make_policy({"arch": arch, "hidden": hidden,
                              **se2_utils.policy_kwargs(ENV_CFG)})


def eval_maps(per_kind: int) -> tuple[list, int]:
    """The first ``per_kind`` interp maps of each kind, and the SE(2) interp step limit."""
    test = se2_eval_set("interp")
    maps = [m for kind in ("cul_de_sac", "parallel_walls")
            for m in [m for m in test.maps if m.kind == kind][:per_kind]]
    return maps, test.max_steps


def closed_loop(policy: nn.Module, maps: Sequence, max_steps: int,
                label: str | None = None) -> SE2EvalResult:
    """Greedy ``evaluate_se2`` with the recipe's SE(2) settings (start facing the goal)."""
    return evaluate_se2(policy, list(maps), max_steps, action="primitives",
                        env_kwargs=se2_utils.env_kwargs(ENV_CFG), label=label)


# ------------------------------------------------------------------ the whole diagnosis
def diagnose(args: argparse.Namespace, progress: Callable[..., Any] | None = None,
             keep: dict | None = None) -> tuple[list[dict], list[dict]]:
    """Run the diagnosis of ``args`` (the parser's namespace); returns ``(fits, labels)``,
    the rows of ``fits.csv`` and ``labels.csv``. ``progress`` makes a progress bar
    (``tqdm``); ``keep``, a dict, receives each ``(expert, arch)``'s fitted policy and
    each ``expert``'s data sets, for checks."""
    fit_maps, held_maps = split_maps(args.held_out_lengths)
    test_maps, test_steps = eval_maps(args.eval_maps)
    out = Path(args.out)
    fits: list[dict] = []
    labels: list[dict] = []
    for expert in args.experts:
        torch.manual_seed(args.seed)
        train = collect(expert, fit_maps, args.frames, args.streams, args.seed,
                        args.start_heading)
        # cycle: env i drives held-out map i (and again), so each map weighs the same
        held = collect(expert, held_maps, args.held_out_frames, args.held_out_streams,
                       args.seed + 1, args.start_heading, sampling="cycle")
        # start facing the goal, as the recipe trains: one episode per map, stats only
        facing = collect(expert, fit_maps, len(fit_maps) * args.goal_steps, len(fit_maps),
                         args.seed, "goal", max_steps=args.goal_steps, sampling="cycle")
        if keep is not None:
            keep[expert] = {"train": train, "held-out": held, "facing": facing}
        for name, data in (("train", train), ("held-out", held),
                           ("train, facing the goal", facing)):
            counted = data[REACHABLE_KEY].squeeze(-1)
            if data is facing:  # each env's first episode only (cycle sampling repeats it)
                counted = counted & (data["is_init"].squeeze(-1).long().cumsum(-1) == 1)
            stats = label_stats(data[LABEL_KEY], data["is_init"], counted)
            episodes = int((data["is_init"].squeeze(-1) & counted).sum())
            labels.append({"expert": expert, "data": name, "episodes": episodes, **stats})
        for arch in args.archs:
            policy = build_policy(arch, args.hidden, args.seed)
            bar = None if progress is None else progress(
                total=args.updates, desc=f"{expert} {arch}", unit="update", leave=False)
            try:
                losses = fit(policy, train, args.updates, args.window, args.lr, progress=bar)
            finally:
                if bar is not None:
                    bar.close()
            if keep is not None:
                keep[expert, arch] = policy
            tr_ok, tr_n = label_accuracy(policy, train)
            ho_ok, ho_n = label_accuracy(policy, held)
            row = {"expert": expert, "arch": arch, "updates": args.updates,
                   "final_loss": sum(losses[-50:]) / len(losses[-50:]),
                   "train_correct": tr_ok, "train_counted": tr_n,
                   "train_accuracy": tr_ok / max(tr_n, 1),
                   "held_out_correct": ho_ok, "held_out_counted": ho_n,
                   "held_out_accuracy": ho_ok / max(ho_n, 1)}
            if test_maps:
                result = closed_loop(policy, test_maps, test_steps, f"{expert} {arch}")
                if not args.no_save:
                    result.to_json(out / f"closed_loop_{expert}_{arch}.json")
                for kind in ("cul_de_sac", "parallel_walls"):
                    eps = [e for e in result.episodes if e["kind"] == kind]
                    row[f"success_{kind}"] = sum(e["success"] for e in eps) / max(len(eps), 1)
                    row[f"collision_{kind}"] = sum(e["collision"] for e in eps) / max(len(eps), 1)
                    row[f"timeout_{kind}"] = sum(e["truncated"] for e in eps) / max(len(eps), 1)
            fits.append(row)
    return fits, labels


# ------------------------------------------------------------------ report
def _pct(x: float) -> str:
    return f"{100 * x:.1f}"


def sizes(args: argparse.Namespace) -> str:
    """The sizes and settings of a run, one paragraph."""
    fit_maps, held_maps = split_maps(args.held_out_lengths)
    steps = -(-args.frames // args.streams)
    held_steps = -(-args.held_out_frames // args.held_out_streams)
    return (
        f"Expert-driven data: {args.streams} envs × {steps} steps = {args.streams * steps} "
        f"frames on the {len(fit_maps)} training-family maps of lengths other than "
        f"{', '.join(map(str, args.held_out_lengths))} (both kinds, every orientation), "
        f"start heading {args.start_heading}, a map drawn at random per episode, env seed "
        f"{args.seed}; held out: {args.held_out_streams} envs × {held_steps} steps = "
        f"{args.held_out_streams * held_steps} frames on the {len(held_maps)} maps of lengths "
        f"{', '.join(map(str, args.held_out_lengths))} (env i drives map i mod "
        f"{len(held_maps)}, episode after episode), env seed {args.seed + 1}; \"facing the "
        f"goal\": one episode on each of the {len(fit_maps)} maps, started as the recipe starts "
        f"them (label statistics only). Fit: "
        f"hidden {args.hidden}, cross-entropy on windows of {args.window} steps × "
        f"{args.streams} streams, {args.updates} Adam updates (lr {args.lr:g}, gradient norm "
        f"clipped at 1), init seed {args.seed}: one seed per fit. Accuracy: greedy primitive "
        f"= label, on the steps where the expert had a path, each stream run from its start "
        f"with the state carried; \"always straight\": the accuracy of a policy that always "
        f"answers \"straight\" on the same steps. Closed loop: greedy `evaluate_se2` on the first "
        f"{args.eval_maps} interp maps of each kind, 400 steps, start facing the goal."
    )


def report(fits: list[dict], labels: list[dict], args: argparse.Namespace) -> str:
    """The markdown of ``diagnose.md``: the fit table, the label table, sizes, command."""
    lines = ["| Expert | Arch | Train acc. % | Held-out acc. % | Held-out, always straight % | "
             "Cul-de-sac success % | Cul-de-sac collision % | Cul-de-sac time-out % | "
             "Parallel walls success % |", "|---|---|---|---|---|---|---|---|---|"]
    straight = {r["expert"]: r["straight"] for r in labels if r["data"] == "held-out"}
    for r in fits:
        if "success_cul_de_sac" in r:
            closed = [_pct(r[f"{k}_cul_de_sac"]) for k in ("success", "collision", "timeout")]
            closed.append(_pct(r["success_parallel_walls"]))
        else:
            closed = ["–"] * 4
        baseline = _pct(straight[r["expert"]]) if r["expert"] in straight else "–"
        lines.append(f"| {r['expert']} | {r['arch'].upper()} | {_pct(r['train_accuracy'])} | "
                     f"{_pct(r['held_out_accuracy'])} | {baseline} | " + " | ".join(closed)
                     + " |")
    lines += ["", "| Expert | Data | Episodes | Counted steps | Label changes % | "
              "A-B-A flips % | Straight % |", "|---|---|---|---|---|---|---|"]
    for r in labels:
        lines.append(f"| {r['expert']} | {r['data']} | {r['episodes']} | {r['steps']} | "
                     f"{_pct(r['change'])} | {_pct(r['flip'])} | {_pct(r['straight'])} |")
    command = " ".join(["python recipes/se2_diagnose.py", shlex.join(args.argv)]).rstrip()
    lines += ["", sizes(args), "", f"Generated by `{command}`."]
    return "\n".join(lines)


def _write_csv(path: Path, rows: list[dict]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fields: list[str] = []
    for r in rows:
        fields += [k for k in r if k not in fields]
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--experts", nargs="+", default=list(EXPERTS), choices=list(EXPERTS))
    p.add_argument("--archs", nargs="+", default=list(ARCHS), choices=list(ARCHS))
    p.add_argument("--frames", type=int, default=30_000, help="expert frames to fit on")
    p.add_argument("--streams", type=int, default=32, help="envs collecting them in parallel "
                   "(also the windows per update)")
    p.add_argument("--held-out-frames", type=int, default=6_000)
    p.add_argument("--held-out-streams", type=int, default=16)
    p.add_argument("--held-out-lengths", nargs="+", type=int, default=[6, 14],
                   help="training-family obstacle lengths kept out of the fit")
    p.add_argument("--start-heading", default="goal", choices=list(se2_utils.START_HEADINGS),
                   help="of the collected episodes: goal (the recipe's; an expert's episode on "
                   "a map is then always the same one) or random (distinct episodes, with "
                   "headings off the primitives' 22.5 degree lattice)")
    p.add_argument("--goal-steps", type=int, default=140,
                   help="steps of the one-episode-per-map label statistics facing the goal "
                   "(the expert's longest train episode takes 131)")
    p.add_argument("--updates", type=int, default=3_000)
    p.add_argument("--window", type=int, default=5, help="truncated-BPTT window (steps)")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--eval-maps", type=int, default=10,
                   help="interp maps per kind for the closed loop (0: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", type=Path, default=REPO / "results" / "se2_diagnose")
    p.add_argument("--docs", type=Path, default=None,
                   help="also rewrite the tables between the page's <!-- MARKER:start/end --> markers")
    p.add_argument("--marker", default=MARKER, help="the page markers' name (--docs)")
    p.add_argument("--no-save", action="store_true", help=argparse.SUPPRESS)
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    for name in ("frames", "streams", "goal_steps", "held_out_frames", "held_out_streams", "updates",
                 "window", "hidden", "threads"):
        if getattr(args, name) < 1:
            parser().error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.eval_maps < 0:
        parser().error(f"--eval-maps must be >= 0, got {args.eval_maps}")
    torch.set_num_threads(args.threads)
    from tqdm.auto import tqdm

    fits, labels = diagnose(args, progress=tqdm)
    args.out.mkdir(parents=True, exist_ok=True)
    _write_csv(args.out / "fits.csv", fits)
    _write_csv(args.out / "labels.csv", labels)
    text = report(fits, labels, args)
    (args.out / "diagnose.md").write_text(text + "\n")
    se2_table.publish(text, args.docs, args.marker)


if __name__ == "__main__":
    main()
