"""VC-dimension estimate of a network's linear readout (paper §VI, Table II).

For the features Ψ [N, D] of the last upstream layer on a data set, and one-vs-all labels
of each action, the VC dimension of the maximal-margin hyperplane is estimated as

    η_est = R²·|w₀|² = (R / Δ)²,

where R is the radius of the smallest ball enclosing all N feature vectors (shared by the
classes, `min_enclosing_ball`) and w₀ the weights of the soft-margin linear SVM (slack
penalty C = 1, `linear_svm`) separating the class from the others, with margin Δ = 1/|w₀|.
`estimate_vc` computes the per-class table; `collect_vc_dataset` records the features of a
policy along expert-driven episodes (the same data for every architecture).

What η_est measures. For a network whose last upstream layer is Linear + ReLU (FF, DNC,
regularized DNC), scaling that layer by s > 0 and the readout's columns by 1/s leaves every
logit unchanged (ReLU is positively homogeneous), yet scales Ψ, and so R, by s. The C = 1
SVM on s·Ψ is the SVM of penalty C·s² on Ψ, so η_est moves with s while the policy does not:
the paper's η_est depends on the scale of the features as much as on their geometry.
``normalize`` gives two invariant forms: ``"radius"`` rescales Ψ to unit radius about the
enclosing ball's centre (invariant to a global scale and a translation), ``"per_unit"``
standardizes each unit over the data set and then rescales to unit radius (invariant to a
positive scale per unit, to a translation and to a permutation of the units). ``C=math.inf``
reads the hard-margin SVM, whose η = R²/Δ² is invariant to a global scale by itself, where
the classes are linearly separable (``VCClassEstimate.separable`` says where they are not).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

from memnav_rl._checks import _as_labels, _fmt, _int_at_least
from memnav_rl.envs import MapSpec, map_set
from memnav_rl.evaluation.generalization.enclosing_ball import Ball, min_enclosing_ball
from memnav_rl.evaluation.generalization.svm import SVMResult, linear_svm
from memnav_rl.evaluation.metrics import labelled_env

__all__ = [
    "ACTION_NAMES",
    "VCClassEstimate",
    "VCDataset",
    "VCEstimate",
    "collect_vc_dataset",
    "estimate_vc",
    "vc_table",
]

ACTION_NAMES = ("down", "right", "up", "left")
NORMALIZE = (None, "radius", "per_unit")
# The hard-margin reading (C = inf): a linear program first says whether the class is
# linearly separable (a (w, b) with yᵢ(w·xᵢ + b) >= 1 exists); if it is, the soft-margin SVM
# equals the hard one as soon as C exceeds the hard solution's largest dual variable, so C
# grows by 100× (in the units where the features span about 1) until no point is left
# inside its margin.
_HARD_C = tuple(10.0**k for k in range(2, 13, 2))
_HARD_SLACK = 1e-6  # yᵢf(xᵢ) >= 1 − this counts as on or outside the margin


def _separable(x: np.ndarray, y: np.ndarray) -> bool:
    """Whether some (w, b) has yᵢ(w·xᵢ + b) >= 1 for all i (an LP feasibility problem)."""
    import scipy.optimize

    n, dim = x.shape
    a_ub = -(y[:, None] * np.hstack([x, np.ones((n, 1))]))
    res = scipy.optimize.linprog(np.zeros(dim + 1), A_ub=a_ub, b_ub=-np.ones(n),
                                 bounds=(None, None), method="highs")
    if res.status not in (0, 2):
        raise RuntimeError(f"the separability LP did not finish: {res.message}")
    return res.status == 0


def _hard_margin_svm(x: np.ndarray, y: np.ndarray) -> SVMResult | None:
    """The hard-margin SVM of separable (x, y) [N, D], [N] in ±1; ``None`` if not separable."""
    if not _separable(x, y):
        return None
    span = float(np.abs(x).max()) or 1.0
    last_error: Exception | None = None
    for c in _HARD_C:
        try:
            svm = linear_svm(x, y, C=c / (span * span))
        except RuntimeError as err:  # a penalty too large for the solver's certificate
            last_error = err
            continue
        if float(np.min(y * svm.decision_function(x))) >= 1.0 - _HARD_SLACK:
            return svm
    raise RuntimeError(
        f"the hard-margin SVM of separable data did not converge for C up to {_HARD_C[-1]:g} "
        f"(in units of the features' span){f': {last_error}' if last_error else ''}"
    )


@dataclass(frozen=True)
class VCClassEstimate:
    """One column of Table II: the one-vs-all SVM of one class.

    Attributes:
        name: the class name (an action, e.g. ``"down"``).
        label: the integer label of the class.
        count: number of samples of the class.
        eta: η_est = R²·|w₀|² (dimensionless).
        margin: Δ = 1/|w₀|, in feature units.
        n_support: number of support vectors.
        train_error: training error of the SVM in percent (0..100).
        separable: for the hard-margin reading (``C=math.inf``), whether the class is
            linearly separable from the others (``eta`` and ``margin`` are NaN where it is
            not); ``None`` for a soft-margin SVM.
    """

    name: str
    label: int
    count: int
    eta: float
    margin: float
    n_support: int
    train_error: float
    separable: bool | None = None


@dataclass(frozen=True)
class VCEstimate:
    """Table II for one model: the shared radius and one `VCClassEstimate` per class.

    Attributes:
        radius: R, radius of the smallest ball enclosing all features.
        ball: the `Ball` itself (centre, support, certificate).
        classes: per-class estimates, in label order.
        n_samples: N.
        dim: D, the feature dimension (of the features given, before any unit is dropped).
        C: the SVM slack penalty used (``inf``: the hard-margin reading).
        normalize: the normalization the SVMs saw (``None``, ``"radius"``, ``"per_unit"``);
            ``radius`` and ``ball`` are those of the normalized features (radius 1 for both
            normalized forms).
        dropped_units: units left out by ``"per_unit"`` because they are constant over the
            data set (dead ReLU units, say): they carry no information and have no scale.
    """

    radius: float
    ball: Ball
    classes: tuple[VCClassEstimate, ...]
    n_samples: int
    dim: int
    C: float
    normalize: str | None = None
    dropped_units: int = 0

    def __getitem__(self, name: str) -> VCClassEstimate:
        for row in self.classes:
            if row.name == name:
                return row
        raise KeyError(f"no class {name!r}; classes are {[r.name for r in self.classes]}")

    @property
    def eta(self) -> dict[str, float]:
        """η_est per class name."""
        return {row.name: row.eta for row in self.classes}

    def rows(self, model: str = "") -> list[dict[str, Any]]:
        """One flat dict per class (for CSV): model, radius, class, count, eta, margin, ..."""
        return [
            {
                "model": model,
                "radius": self.radius,
                "class": row.name,
                "count": row.count,
                "eta_est": row.eta,
                "margin": row.margin,
                "n_support": row.n_support,
                "train_error_pct": row.train_error,
                "n_samples": self.n_samples,
                "C": self.C,
            }
            for row in self.classes
        ]

    def table(self, model: str = "model") -> str:
        """Markdown table laid out as the paper's Table II (one model)."""
        return vc_table({model: self})



def vc_table(estimates: dict[str, VCEstimate]) -> str:
    """Markdown Table II for several models: ``{model name: VCEstimate}``.

    Rows: η_est, margin, nSV and training error (%) per model; columns: the classes of the
    first model; the model cell carries the radius, as in the paper.

    >>> pts = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    >>> print(vc_table({"toy": estimate_vc(pts, [0, 0, 1, 1], class_names=("a", "b"))}))
    | Model (radius) | Measure | a | b |
    |---|---|---|---|
    | toy (2.00) | η_est | 4.0 | 4.0 |
    |  | margin | 1.00 | 1.00 |
    |  | nSV | 2 | 2 |
    |  | Training Err. (%) | 0.0 | 0.0 |
    """
    if not estimates:
        raise ValueError("estimates must name at least one model, got an empty dict")
    names = [row.name for row in next(iter(estimates.values())).classes]
    lines = [
        "| Model (radius) | Measure | " + " | ".join(names) + " |",
        "|---|---|" + "---|" * len(names),
    ]
    for model, est in estimates.items():
        by_name = {row.name: row for row in est.classes}
        cells = [by_name.get(name) for name in names]

        def row(label: str, get: Any, cells: list = cells) -> str:
            values = ["absent" if cell is None else get(cell) for cell in cells]
            return f"| {label} | " + " | ".join(values) + " |"

        lines.append(row(f"{model} ({est.radius:.2f}) | η_est", lambda r: _fmt(r.eta, 1, missing="nan", grouping=True)))
        lines.append(row(" | margin", lambda r: _fmt(r.margin, 2, missing="nan", grouping=True)))
        lines.append(row(" | nSV", lambda r: str(r.n_support)))
        lines.append(row(" | Training Err. (%)", lambda r: f"{r.train_error:.1f}"))
    return "\n".join(lines)



def _normalized(x: np.ndarray, normalize: str | None) -> tuple[np.ndarray, int]:
    """The features the SVMs see under ``normalize``, and the number of units dropped.

    ``"radius"``: (x − c)/R with c, R the enclosing ball of x. ``"per_unit"``: each unit
    centred and divided by its standard deviation over the N samples (units whose values are
    all equal are dropped), then the same rescaling to unit radius.
    """
    dropped = 0
    if normalize == "per_unit":
        mean = x.mean(axis=0)
        centred = x - mean
        std = np.sqrt((centred * centred).mean(axis=0))
        # constant: every value equal to the unit's first one (a dead unit is exactly 0)
        keep = np.any(x != x[:1], axis=0) & (std > 0.0)
        dropped = int((~keep).sum())
        if not keep.any():
            raise ValueError(
                "normalize='per_unit' needs at least one feature unit that varies over the "
                f"data set; all {x.shape[1]} units are constant"
            )
        x = centred[:, keep] / std[keep]
    ball = min_enclosing_ball(x)
    if ball.radius == 0.0:
        raise ValueError(f"normalize={normalize!r} needs features that are not all equal (radius 0)")
    return (x - ball.center) / ball.radius, dropped


def estimate_vc(
    features: Any,
    labels: Any,
    C: float = 1.0,
    class_names: Sequence[str] = ACTION_NAMES,
    normalize: str | None = None,
) -> VCEstimate:
    """η_est = R²·|w₀|² per class (one-vs-all linear SVMs) on features Ψ [N, D].

    Args:
        features: [N, D] finite real array or tensor, the last upstream layer of a network.
        labels: [N] integers in 0..K−1 (K = len(class_names)), e.g. the expert's actions.
        C: SVM slack penalty (the paper's C = 1); ``math.inf`` reads the hard-margin SVM
            (each class's ``separable`` then says whether it is linearly separable).
        class_names: the K class names, in label order (default the four actions).
        normalize: ``None`` (the paper's, on Ψ as it is), ``"radius"`` (Ψ rescaled to unit
            radius about the ball's centre: invariant to a global scale) or ``"per_unit"``
            (each unit standardized over the data set, constant units dropped, then unit
            radius: invariant to a positive scale per unit and to permuting the units).

    Returns:
        `VCEstimate` with the shared radius R and per class η_est, margin, nSV and training
        error (%), printable as Table II with ``.table()``.

    Raises:
        ValueError: bad shapes or values, non-finite features, or a class with no sample
            (or every sample): one-vs-all then has no hyperplane, so the error names the class
            rather than reporting a number for it.

    >>> feats = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.0], [4.0, 0.0]])
    >>> est = estimate_vc(feats, [0, 0, 1, 1], class_names=("near", "far"))
    >>> est.radius, round(est["near"].margin, 6), round(est["near"].eta, 6)
    (2.0, 1.0, 4.0)
    >>> small = estimate_vc(0.1 * feats, [0, 0, 1, 1], class_names=("near", "far"))
    >>> round(small["near"].eta, 6)  # the same classes, a tenth of the scale: C = 1 is now soft
    0.0144
    >>> [round(estimate_vc(s * feats, [0, 0, 1, 1], class_names=("near", "far"),
    ...                    normalize="radius")["near"].eta, 6) for s in (0.1, 1.0, 10.0)]
    [1.0, 1.0, 1.0]
    """
    names = tuple(str(name) for name in class_names)
    if len(names) < 2 or len(set(names)) != len(names):
        raise ValueError(f"class_names must be at least 2 distinct names, got {class_names!r}")
    if normalize not in NORMALIZE:
        raise ValueError(f"normalize must be one of {NORMALIZE}, got {normalize!r}")
    hard = isinstance(C, (int, float, np.floating)) and not isinstance(C, bool) and C == math.inf
    ball = min_enclosing_ball(features)  # validates features: finite [N, D]
    x = features.detach().cpu().numpy() if hasattr(features, "detach") else features
    x = np.asarray(x, dtype=np.float64)
    n, dim = x.shape
    dropped = 0
    if normalize is not None:
        x, dropped = _normalized(x, normalize)
        ball = min_enclosing_ball(x)
    y = _as_labels("labels", labels, n, len(names))
    counts = np.bincount(y, minlength=len(names))
    for label, name in enumerate(names):
        if counts[label] == 0 or counts[label] == n:
            which = "no sample" if counts[label] == 0 else "every sample"
            raise ValueError(
                f"class {name!r} (label {label}) has {which} of the N={n} in labels "
                f"(counts per class: {dict(zip(names, counts.tolist()))}); one-vs-all needs "
                "each class present and absent; drop it from class_names/labels first"
            )
    x = x - ball.center  # translation invariant; keeps the SVM QPs well conditioned
    rows = []
    for label, name in enumerate(names):
        y_pm = np.where(y == label, 1, -1)
        if hard:
            svm = _hard_margin_svm(x, y_pm.astype(np.float64))
            if svm is None:  # not linearly separable: no hard margin
                rows.append(VCClassEstimate(name, label, int(counts[label]), math.nan, math.nan,
                                            0, math.nan, separable=False))
                continue
        else:
            svm = linear_svm(x, y_pm, C=C)
        # (R·|w₀|)², not R²·|w₀|²: with huge (or tiny) features R² or |w₀|² alone can
        # overflow (or underflow) where their product is an ordinary number.
        peak = float(np.abs(svm.weights).max())
        w_norm = peak * float(np.linalg.norm(svm.weights / peak)) if peak > 0.0 else 0.0
        r_w = ball.radius * w_norm
        rows.append(
            VCClassEstimate(
                name=name,
                label=label,
                count=int(counts[label]),
                eta=r_w * r_w,
                margin=svm.margin,
                n_support=svm.n_support,
                train_error=100.0 * svm.train_error,
                separable=True if hard else None,
            )
        )
    return VCEstimate(
        radius=ball.radius,
        ball=ball,
        classes=tuple(rows),
        n_samples=n,
        dim=dim,
        C=float(C),
        normalize=normalize,
        dropped_units=dropped,
    )


@dataclass(frozen=True)
class VCDataset:
    """Features of a policy along expert-driven episodes, and the expert's actions.

    Attributes:
        features: [N, D] float32, the policy's ``"features"`` at every counted step.
        actions: [N] int64, the expert's action (the label) at that step, in 0..3.
        observations: [N, 145] float32, the observation the policy read at that step.
        episode: [N] int64, index (into ``maps``) of the episode of each sample.
        step: [N] int64, the step of each sample within its episode (0 = after reset).
        maps: the map of each episode, in order.
        logits: [N, K] float32, the policy's ``"logits"`` at every counted step (``None``
            for a policy that writes none, e.g. a continuous head).
    """

    features: torch.Tensor
    actions: torch.Tensor
    observations: torch.Tensor
    episode: torch.Tensor
    step: torch.Tensor
    maps: tuple[MapSpec, ...]
    logits: torch.Tensor | None = None


def _episode_maps(maps: Sequence[MapSpec] | str, episodes: int, seed: int) -> list[MapSpec]:
    """``episodes`` maps: shuffled passes over the set (each map once per pass), seeded."""
    pool = map_set(maps, seed=seed) if isinstance(maps, str) else list(maps)
    if not pool or not all(isinstance(m, MapSpec) for m in pool):
        raise TypeError(f"map_set must be a map-set name or a sequence of MapSpec, got {maps!r}")
    rng = np.random.default_rng(seed)
    order: list[int] = []
    while len(order) < episodes:
        order.extend(rng.permutation(len(pool)).tolist())
    return [pool[i] for i in order[:episodes]]



def _drive_expert(
    policy: Callable[[TensorDictBase], TensorDictBase],
    maps: list[MapSpec],
    max_steps: int,
    device: torch.device,
    seed: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """One expert-driven episode per map, batched; the policy reads every step in order.

    Returns (features [B, T, D], actions [B, T], observations [B, T, 145], counted [B, T],
    logits [B, T, K] or ``None``), where ``counted`` marks the steps of each episode up to and
    including its last action.
    """
    env = labelled_env(policy, maps, max_steps, device, seed)
    batch = len(maps)
    try:
        td = env.reset()
        active = torch.ones(batch, dtype=torch.bool, device=device)
        features, actions, observations, counted, logits = [], [], [], [], []
        for _ in range(max_steps):
            td = policy(td)  # reads "observation", "is_init" and its carried state
            if "features" not in td.keys():
                raise ValueError(
                    "policy must write 'features' [B, D] (the last upstream layer); keys "
                    f"after the call: {sorted(str(k) for k in td.keys())}"
                )
            label = td.get("expert_action").reshape(batch)
            features.append(td.get("features").reshape(batch, -1).detach().float().clone())
            if "logits" in td.keys():
                logits.append(td.get("logits").reshape(batch, -1).detach().float().clone())
            observations.append(td.get("observation").reshape(batch, -1).clone())
            actions.append(label.clone())
            counted.append(active.clone())
            td.set("action", label.to(torch.int64))  # the expert drives
            td.set("_step", active.clone())  # finished episodes stay where they ended
            td = env.step(td)
            active = active & ~td.get(("next", "done")).reshape(batch)
            if not bool(active.any()):
                break
            td = step_mdp(td, exclude_done=False)
    finally:
        env.close()
    return (
        torch.stack(features, 1).cpu(),
        torch.stack(actions, 1).cpu(),
        torch.stack(observations, 1).cpu(),
        torch.stack(counted, 1).cpu(),
        torch.stack(logits, 1).cpu() if len(logits) == len(features) else None,
    )


def collect_vc_dataset(
    policy: Callable[[TensorDictBase], TensorDictBase],
    episodes: int = 100,
    map_set: Sequence[MapSpec] | str = "train",
    seed: int = 0,
    max_steps: int = 200,
    batch_size: int = 50,
    device: torch.device | str | None = None,
    progress: bool = False,
) -> VCDataset:
    """The data set of the VC estimate: a policy's features along expert-driven episodes.

    The expert (`AStarExpert`'s label) drives every episode, not the policy, so every
    architecture sees the same states (paper §VI); the policy reads the observations in
    order with its recurrent state carried from step to step (reset by ``"is_init"``), and
    its ``"features"`` are recorded with the expert's action as label. Only the steps of
    each episode up to its end (goal, collision or ``max_steps``) count.

    Args:
        policy: a TensorDictModule reading ``"observation"`` (+ ``"is_init"`` and its state,
            primed by ``policy.make_tensordict_primer()`` when it has one) and writing
            ``"features"`` [B, D]; e.g. ``make_policy("dnc")`` or a loaded checkpoint.
        episodes: number of episodes (the paper: 100).
        map_set: a map-set name or a list of MapSpec; episodes take shuffled passes over
            it (every map once per pass), seeded by ``seed``.
        seed: seeds the map order and the env.
        max_steps: step limit per episode.
        batch_size: episodes run side by side (one env each).
        device: where env and policy run; default the policy's parameter device, else CPU.
        progress: show a tqdm bar over the batches.

    Returns:
        `VCDataset` with features [N, D], actions [N] and, per sample, observation,
        episode and step.

    >>> from memnav_rl.modules import make_policy
    >>> data = collect_vc_dataset(make_policy("ff"), episodes=2, seed=0)
    >>> data.features.shape[1], data.actions.dtype, len(data.maps), int(data.step[0])
    (128, torch.int64, 2, 0)
    """
    if not callable(policy):
        raise TypeError(f"policy must be a TensorDictModule, got {type(policy).__name__}")
    episodes = _int_at_least("episodes", episodes)
    max_steps = _int_at_least("max_steps", max_steps)
    batch_size = min(_int_at_least("batch_size", batch_size), episodes)
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise ValueError(f"seed must be an int, got {seed!r}")
    if device is None:
        params = policy.parameters() if isinstance(policy, torch.nn.Module) else iter(())
        device = next((p.device for p in params), torch.device("cpu"))
    device = torch.device(device)
    maps = _episode_maps(map_set, episodes, int(seed))
    chunks = [maps[s : s + batch_size] for s in range(0, episodes, batch_size)]
    if progress:
        from tqdm.auto import tqdm

        chunks_iter = tqdm(chunks, desc="VC data set", unit="batch")
    else:
        chunks_iter = chunks
    feats, acts, obs, episode, step, logits = [], [], [], [], [], []
    training = policy.training if isinstance(policy, torch.nn.Module) else None
    if training:
        policy.eval()
    try:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            for c, chunk in enumerate(chunks_iter):
                f, a, o, counted, lg = _drive_expert(policy, chunk, max_steps, device, int(seed) + c)
                rows, cols = counted.nonzero(as_tuple=True)  # episode-major, steps in order
                feats.append(f[rows, cols])
                logits.append(None if lg is None else lg[rows, cols])
                acts.append(a[rows, cols])
                obs.append(o[rows, cols])
                episode.append(rows + c * batch_size)
                step.append(cols)
    finally:
        if training:
            policy.train()
    return VCDataset(
        features=torch.cat(feats),
        actions=torch.cat(acts).to(torch.int64),
        observations=torch.cat(obs),
        episode=torch.cat(episode).to(torch.int64),
        step=torch.cat(step).to(torch.int64),
        maps=tuple(maps),
        logits=None if any(lg is None for lg in logits) else torch.cat(logits),
    )
