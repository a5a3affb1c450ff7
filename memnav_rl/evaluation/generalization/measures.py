"""Generalization measures from the literature, beside the paper's η_est (paper §VI).

Each is computed on the training side only, like η_est: the expert-driven data set of
:func:`~memnav_rl.evaluation.collect_vc_dataset` (features Ψ [N, H], logits [N, K], the
expert's labels [N]) and the policy's weights.

- Margins of the network's own logits (Jiang et al. 2019, "Predicting the generalization
  gap in deep networks with margin distributions"): :func:`logit_margins` is
  f_y − max_{j≠y} f_j; :func:`normalized_margins` is the distance of Ψ to the nearest
  decision boundary of the linear readout, min_{j≠y} (f_y − f_j)/|a_y − a_j|, divided by the
  total variation of the features sqrt(tr Cov Ψ); :func:`quantiles` summarizes a
  distribution.
- Sharpness (Keskar et al. 2017; the multiplicative form of Jiang et al. 2020): the rise of
  the training cross-entropy when every weight θ becomes θ(1 + σε), ε ~ N(0, 1), averaged
  over seeded draws (:func:`sharpness`). Being relative to each weight, it is unchanged by
  the rescalings of :func:`~memnav_rl.evaluation.generalization.rescale_features`.
- Norms (Bartlett et al. 2017): :func:`spectral_complexity`, the product of the spectral
  norms of the weight matrices over the margin, and :func:`weight_norm`, their Frobenius
  norm. The matrices are :func:`weight_matrices`: every 2-D weight of the network (for a
  recurrent core that is every matrix on a path from input to logits, the recurrent ones
  W_hh included; for the LRU its complex B and C, each from its real and imaginary parts);
  biases, layer-norm gains and the LRU's diagonal recurrence are not matrices and are left out.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from memnav_rl.evaluation.generalization.reparametrize import feature_layers, rescale_features
from memnav_rl.evaluation.generalization.vc import collect_vc_dataset, estimate_vc

__all__ = [
    "Sharpness",
    "cross_entropy",
    "generalization_measures",
    "logit_margins",
    "normalized_margins",
    "quantiles",
    "readout_weight",
    "sharpness",
    "spectral_complexity",
    "weight_matrices",
    "weight_norm",
]

QUANTILES = (0.05, 0.25, 0.5, 0.75, 0.95)


def _labels_for(logits: torch.Tensor, labels: Any) -> torch.Tensor:
    y = torch.as_tensor(labels)
    if y.dtype == torch.bool or y.is_floating_point() or y.shape != logits.shape[:1]:
        raise ValueError(
            f"labels must be [N] = [{logits.shape[0]}] integers, got shape {tuple(y.shape)} dtype {y.dtype}"
        )
    if y.numel() and (int(y.min()) < 0 or int(y.max()) >= logits.shape[1]):
        raise ValueError(f"labels must lie in 0..{logits.shape[1] - 1}, got {int(y.min())}..{int(y.max())}")
    return y.to(torch.int64)


def _as_logits(logits: Any) -> torch.Tensor:
    t = torch.as_tensor(logits).detach().to(torch.float64)
    if t.ndim != 2 or t.shape[1] < 2 or t.shape[0] < 1:
        raise ValueError(f"logits must be [N, K] with N >= 1 and K >= 2, got shape {tuple(t.shape)}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError("logits must be finite")
    return t


def logit_margins(logits: Any, labels: Any) -> np.ndarray:
    """[N] f_y − max_{j≠y} f_j of logits [N, K] and labels [N] (> 0: classified right).

    >>> logit_margins([[2.0, 0.5, -1.0], [0.0, 1.0, 3.0]], [0, 1]).tolist()
    [1.5, -2.0]
    """
    f = _as_logits(logits)
    y = _labels_for(f, labels)
    own = f.gather(1, y[:, None])[:, 0]
    others = f.scatter(1, y[:, None], -math.inf).max(dim=1).values
    return (own - others).numpy()


def normalized_margins(features: Any, logits: Any, labels: Any, readout_weight: Any) -> np.ndarray:
    """[N] distance of each Ψᵢ to the nearest decision boundary of the readout, over the
    total variation of Ψ (Jiang et al. 2019).

    For a linear readout f = AΨ + a, the boundary between class y and class j is the
    hyperplane (a_y − a_j)·Ψ + (a_y,0 − a_j,0) = 0, at the signed distance
    (f_y − f_j)/|a_y − a_j| from Ψ; the margin is the smallest over j ≠ y, divided by
    sqrt(tr Cov Ψ) (the spread of the features, the same for every sample). Invariant to a
    global scale of Ψ with the readout scaled back (both distances and spread scale alike).

    Args:
        features: [N, H] Ψ. logits: [N, K] the readout's output on Ψ. labels: [N].
        readout_weight: [K, H] A.

    >>> feats = [[0.0], [2.0]]
    >>> A = [[1.0], [-1.0]]  # logits (x, -x): boundary at x = 0
    >>> # x = 2 lies 2 from the boundary; the features' spread (their std) is 1
    >>> normalized_margins(feats, [[0.0, 0.0], [2.0, -2.0]], [0, 0], A).tolist()
    [0.0, 2.0]
    """
    f = _as_logits(logits)
    y = _labels_for(f, labels)
    psi = torch.as_tensor(features).detach().to(torch.float64)
    a = torch.as_tensor(readout_weight).detach().to(torch.float64)
    if psi.ndim != 2 or psi.shape[0] != f.shape[0] or a.shape != (f.shape[1], psi.shape[1]):
        raise ValueError(
            f"features must be [N, H] and readout_weight [K, H] for logits [N, K] = {tuple(f.shape)}; "
            f"got features {tuple(psi.shape)}, readout_weight {tuple(a.shape)}"
        )
    diff_w = torch.linalg.vector_norm(a[y][:, None, :] - a[None, :, :], dim=-1)  # [N, K]
    gap = f.gather(1, y[:, None]) - f  # [N, K]
    dist = gap / diff_w
    dist.scatter_(1, y[:, None], math.inf)
    spread = float(torch.sqrt(psi.var(dim=0, unbiased=False).sum()))
    if spread == 0.0:
        raise ValueError("features do not vary over the data set: their total variation is 0")
    return (dist.min(dim=1).values / spread).numpy()


def quantiles(values: Any, qs: Sequence[float] = QUANTILES) -> dict[str, float]:
    """``{"q05": ..., "q25": ..., ...}``: the quantiles ``qs`` of a distribution (linear
    interpolation).

    >>> quantiles([0.0, 1.0, 2.0, 3.0, 4.0], (0.25, 0.5))
    {'q25': 1.0, 'q50': 2.0}
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or arr.size == 0:
        raise ValueError(f"values must be a non-empty 1-D array, got shape {arr.shape}")
    return {f"q{round(100 * q):02d}": float(np.quantile(arr, q)) for q in qs}


def cross_entropy(logits: Any, labels: Any) -> float:
    """Mean cross-entropy of logits [N, K] against labels [N] (nats).

    >>> round(cross_entropy([[0.0, 0.0]], [1]), 6)  # log 2
    0.693147
    """
    f = _as_logits(logits)
    return float(nn.functional.cross_entropy(f, _labels_for(f, labels)))


def weight_matrices(policy: nn.Module) -> list[tuple[str, torch.Tensor]]:
    """``(name, matrix)`` of every weight matrix of ``policy`` (module doc), in parameter order.

    A pair ``X_real`` / ``X_imag`` of 2-D parameters is one complex matrix ``X``.

    >>> from memnav_rl.modules import make_policy
    >>> [tuple(w.shape) for _, w in weight_matrices(make_policy("ff"))]
    [(128, 145), (128, 128), (128, 128), (4, 128)]
    """
    params = {n: p.detach() for n, p in policy.named_parameters() if p.ndim == 2 and p.is_floating_point()}
    out = []
    for name, p in params.items():
        if name.endswith("_imag") and name.removesuffix("_imag") + "_real" in params:
            continue
        if name.endswith("_real") and name.removesuffix("_real") + "_imag" in params:
            imag = params[name.removesuffix("_real") + "_imag"]
            out.append((name.removesuffix("_real"), torch.complex(p.double(), imag.double())))
        else:
            out.append((name, p.double()))
    if not out:
        raise ValueError(f"policy {type(policy).__name__} has no 2-D weight")
    return out


def weight_norm(policy: nn.Module) -> float:
    """sqrt(Σ |W|_F²) over :func:`weight_matrices` (the plain L2 norm of the weights)."""
    return math.sqrt(sum(float(torch.linalg.matrix_norm(w, "fro")) ** 2 for _, w in weight_matrices(policy)))


def spectral_complexity(policy: nn.Module, margin: float) -> dict[str, float]:
    """The product of the spectral norms of :func:`weight_matrices`, and that over ``margin``.

    Returns ``{"log10_spectral_product": log10 Π|W|₂, "log10_spectral_over_margin":
    log10(Π|W|₂ / margin)}`` (logarithms: the product spans decades); the second is ``inf``
    where ``margin <= 0`` (Bartlett et al. take a quantile of the logit margins, e.g. the
    10th percentile, that is positive for a network that fits most of its data).
    """
    log_prod = sum(math.log10(float(torch.linalg.matrix_norm(w, 2))) for _, w in weight_matrices(policy))
    over = log_prod - math.log10(margin) if margin > 0 else math.inf
    return {"log10_spectral_product": log_prod, "log10_spectral_over_margin": over}


@dataclass(frozen=True)
class Sharpness:
    """The rise of the training cross-entropy under multiplicative weight noise.

    Attributes:
        base: the cross-entropy of the unperturbed policy (nats).
        rise: mean over draws of (perturbed − base).
        rise_std: standard deviation of the rise over the draws (ddof 1; 0 for one draw).
        sigma: relative size of the noise.
        draws: number of draws.
    """

    base: float
    rise: float
    rise_std: float
    sigma: float
    draws: int


def sharpness(
    policy: nn.Module,
    logits_of: Callable[[nn.Module], tuple[torch.Tensor, torch.Tensor]],
    sigma: float = 0.05,
    draws: int = 8,
    seed: int = 0,
) -> Sharpness:
    """Rise of the training cross-entropy when each weight θ becomes θ·(1 + σε), ε ~ N(0, 1).

    Args:
        policy: the network (left unchanged: each draw perturbs a copy).
        logits_of: ``net -> (logits [N, K], labels [N])`` on the training data; the same data
            for every net (for a sequence policy: re-run the expert-driven episodes, e.g.
            ``lambda net: (collect_vc_dataset(net).logits, ...)``: the expert drives, so the
            states do not depend on the net).
        sigma: relative noise size, > 0.
        draws: number of perturbations, >= 1.
        seed: seeds the noise (draw k uses ``torch.Generator().manual_seed(seed + k)``).

    >>> net = nn.Linear(2, 2)
    >>> x, y = torch.randn(16, 2, generator=torch.Generator().manual_seed(0)), torch.arange(16) % 2
    >>> s = sharpness(net, lambda m: (m(x).detach(), y), sigma=0.1, draws=4)
    >>> s.draws, s.sigma, s.base == cross_entropy(net(x).detach(), y)
    (4, 0.1, True)
    """
    if not (isinstance(sigma, (int, float)) and math.isfinite(sigma) and sigma > 0):
        raise ValueError(f"sigma must be a finite number > 0, got {sigma!r}")
    if isinstance(draws, bool) or not isinstance(draws, int) or draws < 1:
        raise ValueError(f"draws must be an int >= 1, got {draws!r}")
    base_logits, labels = logits_of(policy)
    base = cross_entropy(base_logits, labels)
    rises = []
    for k in range(draws):
        gen = torch.Generator().manual_seed(int(seed) + k)
        twin = copy.deepcopy(policy)
        with torch.no_grad():
            for p in twin.parameters():
                noise = torch.randn(p.shape, generator=gen, dtype=torch.float64)
                p.mul_((1.0 + sigma * noise).to(p.dtype))
        logits, labels_k = logits_of(twin)
        rises.append(cross_entropy(logits, labels_k) - base)
    arr = np.asarray(rises)
    return Sharpness(
        base=base,
        rise=float(arr.mean()),
        rise_std=float(arr.std(ddof=1)) if draws > 1 else 0.0,
        sigma=float(sigma),
        draws=draws,
    )


def readout_weight(policy: nn.Module) -> torch.Tensor:
    """[K, H] the readout's weight A (logits = AΨ + a)."""
    return feature_layers(policy)[1].weight.detach()


# The rescalings of the reparametrization check: two global factors and one per unit.
GLOBAL_SCALES = (0.1, 10.0)
PER_UNIT_RANGE = (0.1, 10.0)  # per-unit factors log-uniform in this range, seeded


def _class_mean(values: Sequence[float]) -> float:
    arr = np.asarray(values, dtype=np.float64)
    return float(arr.mean()) if np.all(np.isfinite(arr)) else math.nan


def _vc_summary(prefix: str, est: Any) -> dict[str, float]:
    """η_est, radius and margin (class means) of one `VCEstimate`, names prefixed."""
    return {
        f"{prefix}eta_est": _class_mean([c.eta for c in est.classes]),
        f"{prefix}radius": est.radius,
        f"{prefix}margin": _class_mean([c.margin for c in est.classes]),
    }


def generalization_measures(
    policy: nn.Module,
    episodes: int = 100,
    seed: int = 0,
    sigma: float = 0.05,
    sharpness_draws: int = 5,
    train_success: Callable[[nn.Module], dict[str, float]] | None = None,
    reparametrize: bool = True,
) -> dict[str, float]:
    """Every measure of this module, and η_est in all its forms, for one trained policy.

    The data set is the paper's: ``episodes`` expert-driven episodes on the training maps
    (:func:`collect_vc_dataset`, seeded by ``seed``), labelled by the expert's actions.

    Returns a flat ``{name: value}``:

    - ``eta_est``, ``radius``, ``margin``, ``train_error_pct``: the paper's (C = 1, class means);
      ``eta_est_radius``, ``eta_est_per_unit`` (``dropped_units``): the invariant forms;
      ``eta_hard``: the hard-margin η (NaN unless every class is linearly separable;
      ``separable_classes`` counts those that are).
    - ``logit_margin_qNN``, ``normalized_margin_qNN``: the margin distributions' quantiles.
    - ``train_cross_entropy``, ``sharpness``, ``sharpness_std`` (σ = ``sigma``, seeded draws).
    - ``log10_spectral_product``, ``log10_spectral_over_margin`` (the margin: the 10th
      percentile of the logit margins), ``weight_norm``.
    - ``train_success`` etc.: whatever ``train_success(policy)`` returns, prefixed.
    - ``reparam_<s>_<measure>`` for s in 0.1, 10 and ``per_unit`` (seeded factors):
      ``eta_est``, ``radius``, ``margin``, the invariant form that claims invariance to that
      rescaling (``eta_est_radius`` for a global factor, ``eta_est_per_unit`` per unit) and
      ``max_logit_change``
      (the largest change of any logit on the data set: float rounding only), for policies
      with a Linear + ReLU last upstream layer (``reparametrize=True``).
    """
    policy.eval()
    data = collect_vc_dataset(policy, episodes=episodes, map_set="train", seed=seed,
                              batch_size=min(50, episodes))
    if data.logits is None:
        raise ValueError("policy writes no 'logits': these measures need a discrete head")
    feats, labels, logits = data.features, data.actions, data.logits
    paper = estimate_vc(feats, labels, C=1.0)
    out = _vc_summary("", paper)
    out["train_error_pct"] = _class_mean([c.train_error for c in paper.classes])
    for norm in ("radius", "per_unit"):
        est = estimate_vc(feats, labels, C=1.0, normalize=norm)
        out[f"eta_est_{norm}"] = _class_mean([c.eta for c in est.classes])
        if norm == "per_unit":
            out["dropped_units"] = float(est.dropped_units)
    hard = estimate_vc(feats, labels, C=math.inf)
    out["eta_hard"] = _class_mean([c.eta for c in hard.classes])
    out["separable_classes"] = float(sum(bool(c.separable) for c in hard.classes))
    margins = logit_margins(logits, labels)
    out.update({f"logit_margin_{k}": v for k, v in quantiles(margins).items()})
    weight = readout_weight(policy)
    normalized = normalized_margins(feats, logits, labels, weight)
    out.update({f"normalized_margin_{k}": v for k, v in quantiles(normalized).items()})

    def logits_of(net: nn.Module) -> tuple[torch.Tensor, torch.Tensor]:
        d = collect_vc_dataset(net, episodes=episodes, map_set="train", seed=seed,
                               batch_size=min(50, episodes))
        return d.logits, d.actions

    sharp = sharpness(policy, logits_of, sigma=sigma, draws=sharpness_draws, seed=seed)
    out.update(train_cross_entropy=sharp.base, sharpness=sharp.rise, sharpness_std=sharp.rise_std)
    out.update(spectral_complexity(policy, float(np.quantile(margins, 0.1))))
    out["weight_norm"] = weight_norm(policy)
    if train_success is not None:
        out.update({f"train_{k}": float(v) for k, v in train_success(policy).items()})
    if reparametrize and feature_layers(policy)[0] is not None:
        width = feature_layers(policy)[0].out_features
        low, high = (math.log(v) for v in PER_UNIT_RANGE)
        gen = torch.Generator().manual_seed(int(seed))
        per = torch.exp(low + (high - low) * torch.rand(width, generator=gen, dtype=torch.float64))
        for tag, scale in [*((f"{s:g}", s) for s in GLOBAL_SCALES), ("per_unit", per)]:
            twin = rescale_features(policy, scale)
            d = collect_vc_dataset(twin, episodes=episodes, map_set="train", seed=seed,
                                   batch_size=min(50, episodes))
            prefix = f"reparam_{tag}_"
            out.update(_vc_summary(prefix, estimate_vc(d.features, d.actions, C=1.0)))
            # the invariant form that claims invariance to this rescaling
            norm = "per_unit" if tag == "per_unit" else "radius"
            est = estimate_vc(d.features, d.actions, C=1.0, normalize=norm)
            out[f"{prefix}eta_est_{norm}"] = _class_mean([c.eta for c in est.classes])
            out[f"{prefix}max_logit_change"] = float((d.logits - logits).abs().max())
    return out
