"""The DAgger objective of paper §V: cross-entropy to the expert's action, plus L2 (§VII-B).

For each learner window ``D`` of Algorithm 1 (a ``[B, T]`` batch of the policy's own
steps, each labelled with the expert's action ``mu(i_t)``), the objective is

    H = (1 / B) sum_b sum_{t in D_b, valid} -log softmax(logits_bt)[expert_action_bt]
        + lambda * sum_{theta in Theta_reg} ||theta||^2

i.e. each learner's cross-entropy is *summed* over its window, as Algorithm 1 accumulates
``d theta`` over its ``j_max`` steps, and averaged over the ``B`` learners of the batch
(``reduction="window"``, the default); ``reduction="step"`` averages over valid steps
instead (``T`` times smaller, which makes the L2 term relatively ``T`` times stronger).

The logits are recomputed with the *current* parameters, in TorchRL's recurrent mode, from
the recurrent state the collector stored at the start of the window (truncated BPTT over
the ``T`` steps; the stored state itself is data and receives no gradient). That state is
read from the policy's state entries (TorchRL's ``Collector`` stores them at every step),
or unpacked from ``"window_state"``, where
:class:`~memnav_rl.modules.WindowStateCollector` keeps only each window's start: the
numbers are the same either way. The L2 term is
used for the regularized DNC only (``Theta_reg`` = the parameters that use or update the
memory and the LSTM, ``lambda = 0.1`` in the paper).

Continuous actions (beyond the paper: the SE(2) robot's ``(v, ω)``). With
``objective="gaussian_nll"`` the per-step term is the negative log-likelihood of the
expert's action ``a`` ``[A]`` under the policy's diagonal Gaussian ``N(loc, scale²)``
(``make_policy(..., action="continuous")`` writes ``"loc"`` and a state-independent,
learned ``"scale"``):

    nll_t = sum_{i<A} [ (a_i - loc_i)^2 / (2 scale_i^2) + log scale_i + log(2 pi) / 2 ]

and ``objective="mse"`` uses ``mean_{i<A} (a_i - loc_i)^2`` instead. Both are reduced over
the window exactly as the cross-entropy (``reduction``, masks). The Gaussian NLL is the
default for continuous actions, for two reasons. It is the continuous analogue of the
cross-entropy: both are ``-log mu_theta(a_expert | history)``, so DAgger still fits the
*distribution* the workers sample from, and its scale learns how far the sampled actions
stray from the expert's (the discrete policy's softmax temperature, here per action
dimension). And it weighs the action dimensions by ``1 / scale_i^2``, an estimate of each
one's residual error, so ``v`` in m/s and ``ω`` in rad/s need no hand-set unit weights,
which MSE's sum of squares in raw units would impose. MSE is kept for comparison (it has
no scale; the policy's ``"scale"`` then gets no gradient).

With ``objective="mixture_nll"`` the policy is a mixture of ``K`` diagonal Gaussians
(``make_policy(..., action="continuous", continuous_head="mixture")``, which writes the
component ``"logits"`` ``[K]``, ``"loc"`` and ``"scale"`` ``[K, A]``,
:mod:`memnav_rl.modules.mixture`), and the per-step term is its negative log-likelihood,

    nll_t = -log sum_{k<K} softmax(logits)_k N(a; loc_k, diag(scale_k^2))

computed by a log-sum-exp over the components
(:func:`~memnav_rl.modules.mixture.mixture_log_prob`). It is again
``-log mu_theta(a_expert | history)``, now of a distribution that can put its mass on
each of the expert's modes (drive at ``v_max``, turn in place at ``v = 0``) instead of
between them; with ``K = 1`` it is exactly the Gaussian NLL above. Its ``"accuracy"`` and
``"action_error"`` are those of the greedy action, the most probable component's mean.

With ``objective="anchored_nll"`` the policy's head is an
:class:`~memnav_rl.modules.mixture.AnchoredMixtureHead` (``continuous_head="anchored"``:
one component per anchor, e.g. per SE(2) motion primitive), and the label's component is
not latent but its nearest anchor ``k*``:

    nll_t = -log softmax(logits)_k* - log N(a; loc_k*, diag(scale_k*^2))

(:func:`~memnav_rl.modules.mixture.anchored_log_prob`): the cross-entropy of the anchors'
classifier plus the Gaussian NLL of the residual, an upper bound on the mixture's NLL.
A label on an anchor leaves that component's mean on it (the module's doc says why the
latent mixture's does not). The loss reads the anchors from the policy's head.

The objective is named, not inferred from the policy, as for the other objectives: the
loss reads tensordict keys and works with any module that writes them (a bare
``TensorDictModule`` as in the example below), and a mixture's ``"loc"`` ``[*B, T, K, A]``
given to ``"gaussian_nll"`` (or a Gaussian's ``[*B, T, A]`` to ``"mixture_nll"``) is
refused with a message naming the objective that fits.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from memnav_rl.modules.mixture import (
    AnchoredMixtureHead,
    anchored_log_prob,
    diagonal_gaussian_nll,
    greedy_component_mean,
    mixture_log_prob,
)
from memnav_rl.modules.window_state import unpack_window_state, window_state_layout

__all__ = ["DAGGER_OBJECTIVES", "L2_NORMS", "DAggerLoss"]

_REDUCTIONS = ("window", "step")
DAGGER_OBJECTIVES = ("cross_entropy", "gaussian_nll", "mse", "mixture_nll", "anchored_nll")
"""The per-step terms of :class:`DAggerLoss`: the paper's cross-entropy over discrete
actions, and the Gaussian NLL, mean squared error, Gaussian-mixture NLL or anchored
mixture NLL over continuous ones (module doc)."""
_MIXTURE_OBJECTIVES = ("mixture_nll", "anchored_nll")  # over a mixture's [K] components
L2_NORMS = ("sum", "half_sum", "mean")
"""How the L2 penalty over the group Θ is normalised (the paper does not say):
``"sum"`` λ·Σθ², ``"half_sum"`` ½λ·Σθ², ``"mean"`` λ·Σθ²/|Θ| (the mean over the group's
scalars). Decoupled weight decay is an optimizer setting, not a loss term."""


def _regularization_of(policy: nn.Module) -> tuple[list[nn.Parameter], float]:
    """The policy's own L2 group and coefficient, if it declares one (else ``([], 0.0)``)."""
    for module in policy.modules():
        group = getattr(module, "regularized_parameters", None)
        coef = getattr(module, "l2_lambda", None)
        if callable(group) and coef is not None:
            params = list(group())
            if params and float(coef) > 0:
                return params, float(coef)
    return [], 0.0


class DAggerLoss(LossModule):
    """Cross-entropy of the policy's logits against ``"expert_action"``, plus optional L2.

    With ``objective="gaussian_nll"`` or ``"mse"`` the target is a continuous action and
    the policy's ``"loc"`` (and ``"scale"``) replace the logits; with ``"mixture_nll"``
    the logits are a mixture's component logits, beside its ``"loc"`` and ``"scale"``;
    ``"anchored_nll"`` is over the same keys, for a policy with an anchored head
    (module doc).

    Args:
        policy: a TensorDictModule writing ``"logits"`` ``[*B, T, A]`` from the window
            (recurrent policies must honour :func:`torchrl.modules.set_recurrent_mode`,
            which this loss switches on); for the continuous objectives ``"loc"``
            ``[*B, T, A]`` and, for ``"gaussian_nll"``, ``"scale"`` ``[*B, T, A]`` (> 0);
            for ``"mixture_nll"`` and ``"anchored_nll"`` ``"logits"`` ``[*B, T, K]``,
            ``"loc"`` and ``"scale"`` ``[*B, T, K, A]``; for ``"anchored_nll"`` it holds
            one :class:`~memnav_rl.modules.mixture.AnchoredMixtureHead`, whose anchors
            the loss reads.

    Keyword Args:
        l2_lambda: ``lambda`` of the L2 penalty. ``None`` (default) takes the policy's own
            declaration (a module with ``regularized_parameters()`` and ``l2_lambda``, as
            ``make_policy("dnc_reg")`` has: lambda = 0.1) and otherwise uses no penalty.
        l2_params: the parameters penalised; ``None`` takes the policy's declaration
            (required when ``l2_lambda > 0`` and the policy declares none).
        l2_norm: the penalty's normalisation, one of :data:`L2_NORMS`. The default
            ``"mean"`` is λ·mean θ² over the group's scalars, the reading of the paper's
            unstated normalisation that the reproduction study settled
            (``docs/reproduction.md``): under ``"sum"`` (λ·Σθ²) the paper's λ = 0.1 on
            dnc_reg's 212k parameters does not learn.
        mask_unreachable: if ``True`` (default), steps whose ``"expert_reachable"`` is
            ``False`` (no path on the expert's map, so its label is meaningless) are left
            out, along with steps masked by TorchRL's ``("collector", "mask")``.
        reduction: ``"window"`` (default: sum over each learner's ``T`` steps, mean over
            the learners — the leading batch dimensions) or ``"step"`` (mean over valid
            steps).
        objective: one of :data:`DAGGER_OBJECTIVES`: ``"cross_entropy"`` (default, integer
            labels ``[*B, T]``), ``"gaussian_nll"``, ``"mse"``, ``"mixture_nll"`` or
            ``"anchored_nll"`` (float labels ``[*B, T, A]``, e.g. the SE(2) expert's
            ``(v, ω)``).
        accuracy_tolerance: continuous objectives only: a step counts as correct for
            ``"accuracy"`` when ``|loc_i - a_i| <= tol_i`` in every dimension ``i`` (for
            the mixtures, ``loc`` of the most probable component); a
            float or one per dimension, in the action's units (default 0.1: 0.1 m/s and
            0.1 rad/s for the SE(2) robot).

    Input keys: ``"observation"`` and the policy's other inputs (its recurrent state at the
    window's first step, or the packed ``"window_state"`` of
    :class:`~memnav_rl.modules.WindowStateCollector`), ``"expert_action"`` ``[*B, T]``
    int64, optionally ``"expert_reachable"`` ``[*B, T, 1]`` bool, and
    ``("collector", "mask")`` ``[*B, T]`` bool. A policy with two recurrent modules that
    share a state key is refused (``ValueError``).

    Output (a TensorDict of scalars): ``"loss_objective"`` (the cross-entropy, nats,
    reduced as ``reduction`` says), ``"loss_l2"`` (the L2 penalty, normalised as ``l2_norm`` says; zero without one),
    ``"accuracy"`` (fraction of valid steps whose argmax equals the expert's action; a
    metric, detached) and ``"num_valid"`` (number of valid steps). Optimise the sum of
    the ``"loss_*"`` entries. The continuous objectives also write ``"action_error"``:
    the mean ``|loc_i - a_i|`` over valid steps and action dimensions (detached; the
    greedy component's ``loc`` for ``"mixture_nll"``).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> policy = TensorDictModule(torch.nn.Linear(145, 4), ["observation"], ["logits"])
    >>> loss = DAggerLoss(policy)
    >>> td = TensorDict({"observation": torch.randn(2, 5, 145),
    ...                  "expert_action": torch.randint(4, (2, 5))}, [2, 5])
    >>> out = loss(td)
    >>> sorted(out.keys())
    ['accuracy', 'loss_l2', 'loss_objective', 'num_valid']
    >>> int(out["num_valid"])
    10
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable input keys (``loss.set_keys(expert_action=...)``).

        Attributes:
            logits: the policy's logits (a mixture's component logits for
                ``"mixture_nll"``). Defaults to ``"logits"``.
            expert_action: the expert's label. Defaults to ``"expert_action"``.
            expert_reachable: whether that label is meaningful. Defaults to
                ``"expert_reachable"``.
            loc: the continuous policy's mean action (each component's, for a mixture).
                Defaults to ``"loc"``.
            scale: the continuous policy's standard deviation (each component's).
                Defaults to ``"scale"``.
        """

        logits: NestedKey = "logits"
        expert_action: NestedKey = "expert_action"
        expert_reachable: NestedKey = "expert_reachable"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"

    default_keys = _AcceptedKeys

    def __init__(
        self,
        policy: TensorDictModuleBase,
        *,
        l2_lambda: float | None = None,
        l2_params: Iterable[nn.Parameter] | None = None,
        mask_unreachable: bool = True,
        reduction: str = "window",
        l2_norm: str = "mean",
        objective: str = "cross_entropy",
        accuracy_tolerance: float | Sequence[float] = 0.1,
    ) -> None:
        super().__init__()
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        if objective not in DAGGER_OBJECTIVES:
            raise ValueError(f"objective must be one of {DAGGER_OBJECTIVES}, got {objective!r}")
        self.objective = objective
        self.accuracy_tolerance = _check_tolerance(accuracy_tolerance)
        if l2_norm not in L2_NORMS:
            raise ValueError(f"l2_norm must be one of {L2_NORMS}, got {l2_norm!r}")
        self.reduction = reduction
        self.l2_norm = l2_norm
        if not isinstance(policy, nn.Module):
            raise TypeError(f"policy must be a TensorDictModule, got {type(policy).__name__}")
        self._anchored_head: tuple[AnchoredMixtureHead, ...] = ()  # a tuple: not a submodule
        if objective == "anchored_nll":
            heads = [m for m in policy.modules() if isinstance(m, AnchoredMixtureHead)]
            if len(heads) != 1:
                raise ValueError(
                    f"objective='anchored_nll' needs a policy with one AnchoredMixtureHead "
                    f"(make_policy(..., action='continuous', continuous_head='anchored', "
                    f"anchors=...)), found {len(heads)}"
                )
            self._anchored_head = (heads[0],)
        self._window_layout = window_state_layout(policy)  # refuses shared state keys
        own_params, own_coef = _regularization_of(policy)
        coef = own_coef if l2_lambda is None else l2_lambda
        if not isinstance(coef, (int, float)) or isinstance(coef, bool) or coef < 0:
            raise ValueError(f"l2_lambda must be a float >= 0 or None, got {l2_lambda!r}")
        params = own_params if l2_params is None else list(l2_params)
        if coef > 0 and not params:
            raise ValueError(
                f"l2_lambda={coef} needs parameters to penalise: pass l2_params, or use a "
                "policy that declares regularized_parameters() (arch 'dnc_reg')"
            )
        policy_ids = {id(p) for p in policy.parameters()}
        stray = [i for i, p in enumerate(params) if id(p) not in policy_ids]
        if stray:
            raise ValueError(
                f"l2_params entries {stray} are not parameters of the policy; pass a subset "
                "of policy.parameters()"
            )
        self.policy = policy
        self.l2_lambda = float(coef) if params else 0.0
        self._l2_ids = [id(p) for p in params] if self.l2_lambda > 0 else []
        self.mask_unreachable = bool(mask_unreachable)
        self.in_keys = ["observation", self.tensor_keys.expert_action]
        self.out_keys = ["loss_objective", "loss_l2", "accuracy", "num_valid"]
        if self.continuous:
            self.out_keys.append("action_error")

    @property
    def continuous(self) -> bool:
        """Whether the objective is over continuous actions (``"gaussian_nll"``, ``"mse"``,
        ``"mixture_nll"``)."""
        return self.objective != "cross_entropy"

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        """No value estimator: nothing to forward."""

    def l2_parameters(self) -> list[nn.Parameter]:
        """The parameters in the L2 penalty (empty without one)."""
        by_id = {id(p): p for p in self.policy.parameters()}
        return [by_id[i] for i in self._l2_ids]

    def l2_penalty(self) -> torch.Tensor:
        """``lambda * sum_{theta in Theta_reg} ||theta||^2``, normalised as ``l2_norm`` says
        (a scalar; zero if unused)."""
        params = self.l2_parameters()
        if not params:
            first = next(self.policy.parameters(), None)
            return torch.zeros((), device=None if first is None else first.device)
        total = sum(p.pow(2).sum() for p in params)
        if self.l2_norm == "half_sum":
            total = 0.5 * total
        elif self.l2_norm == "mean":
            total = total / sum(p.numel() for p in params)
        return self.l2_lambda * total

    def valid_mask(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Boolean ``[*B, T]`` of the steps that count (reachable expert, collector mask)."""
        target = tensordict.get(self.tensor_keys.expert_action)
        shape = target.shape[:-1] if self.continuous else target.shape
        valid = torch.ones(shape, dtype=torch.bool, device=target.device)
        if self.mask_unreachable:
            reachable = tensordict.get(self.tensor_keys.expert_reachable, default=None)
            if reachable is not None:
                valid = valid & reachable.reshape(shape).bool()
        for key in self._loss_mask_keys():
            mask = tensordict.get(key, default=None)
            if mask is not None:
                valid = valid & mask.reshape(shape).bool()
        return valid

    def _reduce(self, per_step: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """``per_step`` ``[*B, T]`` summed over the valid steps, then divided as
        ``reduction`` says (by the learners, or by the valid steps)."""
        total = torch.where(valid, per_step, torch.zeros_like(per_step)).sum()
        if self.reduction == "window":
            learners = max(1, valid[..., 0].numel()) if valid.ndim > 0 else 1
            return total / learners
        return total / valid.sum().clamp_min(1)

    def _required(self, work: TensorDictBase, name: str) -> torch.Tensor:
        """The policy's output under ``tensor_keys.<name>``, or a ``KeyError`` saying which
        head writes it."""
        key = getattr(self.tensor_keys, name)
        value = work.get(key, default=None)
        if value is None:
            head = (
                "action='continuous', continuous_head='mixture' or 'anchored'"
                if self.objective in _MIXTURE_OBJECTIVES
                else "action='continuous'"
            )
            raise KeyError(
                f"objective={self.objective!r} needs the policy to write {key!r} "
                f"(make_policy(..., {head}) does)"
            )
        return value

    def _continuous_terms(
        self, work: TensorDictBase, target: torch.Tensor, valid: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Per-step loss ``[*B, T]``, per-step correctness and the summed absolute error of
        the policy's point action (``loc``; the greedy component's ``loc`` for a mixture)."""
        loc = self._required(work, "loc")
        if self.objective in _MIXTURE_OBJECTIVES:
            logits = self._required(work, "logits")
            components = logits.shape[-1] if logits.ndim else 0
            expected = (*target.shape[:-1], components, target.shape[-1])
            if logits.shape[:-1] != target.shape[:-1] or loc.shape != expected:
                raise ValueError(
                    f"objective={self.objective!r} needs {self.tensor_keys.logits!r} [*B, T, K] and "
                    f"{self.tensor_keys.loc!r} [*B, T, K, A] for {self.tensor_keys.expert_action!r} "
                    f"of shape {tuple(target.shape)}, got {tuple(logits.shape)} and "
                    f"{tuple(loc.shape)} (a single Gaussian's loc goes with 'gaussian_nll')"
                )
            point = greedy_component_mean(logits, loc)
        else:
            if loc.shape != target.shape:
                hint = (
                    " (a mixture head's per-component loc goes with objective='mixture_nll')"
                    if loc.ndim == target.ndim + 1
                    else ""
                )
                raise ValueError(
                    f"{self.tensor_keys.loc!r} of shape {tuple(loc.shape)} does not match "
                    f"{self.tensor_keys.expert_action!r} of shape {tuple(target.shape)}{hint}"
                )
            point = loc
        # invalid steps score the policy's own point action: finite, and masked out anyway
        safe = torch.where(valid.unsqueeze(-1), target.to(loc.dtype), point.detach())
        if self.objective == "mse":
            per_step = (loc - safe).pow(2).mean(-1)
        elif self.objective == "gaussian_nll":
            scale = self._required(work, "scale").expand_as(loc)
            per_step = diagonal_gaussian_nll(safe, loc, scale)
        elif self.objective == "mixture_nll":
            scale = self._required(work, "scale").expand_as(loc)
            per_step = -mixture_log_prob(logits, loc, scale, safe)
        else:
            scale = self._required(work, "scale").expand_as(loc)
            head = self._anchored_head[0]
            if head.components != logits.shape[-1]:
                raise ValueError(
                    f"objective='anchored_nll': the policy's anchored head has {head.components} "
                    f"anchors, but {self.tensor_keys.logits!r} has {logits.shape[-1]} components"
                )
            per_step = -anchored_log_prob(logits, loc, scale, safe, head.anchors, head.half_range)
        with torch.no_grad():
            diff = point - safe
            tol = torch.as_tensor(self.accuracy_tolerance, dtype=loc.dtype, device=loc.device)
            close = (diff.abs() <= tol).all(-1) & valid
            abs_error = torch.where(valid.unsqueeze(-1), diff.abs(), torch.zeros_like(diff)).sum()
        return per_step, close, abs_error

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Recompute the policy's outputs on the window and return the loss terms."""
        target = tensordict.get(self.tensor_keys.expert_action)
        if self.continuous:
            if not target.is_floating_point() or target.ndim < 2:
                raise TypeError(
                    f"objective={self.objective!r} needs {self.tensor_keys.expert_action!r} to "
                    f"hold float actions [*B, T, A], got dtype {target.dtype} and shape "
                    f"{tuple(target.shape)} (integer labels go with objective='cross_entropy')"
                )
        elif target.dtype not in (torch.int64, torch.int32):
            raise TypeError(
                f"{self.tensor_keys.expert_action!r} must hold integer actions, got {target.dtype}"
                " (continuous labels need objective='gaussian_nll', 'mse' or 'mixture_nll')"
            )
        valid = self.valid_mask(tensordict)
        drop = [self.tensor_keys.logits, self.tensor_keys.loc, self.tensor_keys.scale, "action"]
        work = tensordict.exclude(*drop).copy()
        work = self.policy(unpack_window_state(work, self._window_layout))
        num_valid = valid.sum()
        denom = num_valid.clamp_min(1)
        extra = {}
        if self.continuous:
            per_step, correct, abs_error = self._continuous_terms(work, target, valid)
            loss_objective = self._reduce(per_step, valid)
            accuracy = correct.sum().float() / denom
            extra["action_error"] = abs_error / (denom * target.shape[-1])
        else:
            logits = work.get(self.tensor_keys.logits)
            if logits.shape[:-1] != target.shape:
                raise ValueError(
                    f"logits of shape {tuple(logits.shape)} do not match expert_action of shape "
                    f"{tuple(target.shape)}"
                )
            safe_target = torch.where(valid, target, torch.zeros_like(target)).long()
            ce = nn.functional.cross_entropy(
                logits.flatten(0, -2), safe_target.flatten(), reduction="none"
            ).reshape(target.shape)
            loss_objective = self._reduce(ce, valid)
            with torch.no_grad():
                correct = (logits.argmax(-1) == target) & valid
                accuracy = correct.sum().float() / denom
        return TensorDict(
            {
                "loss_objective": loss_objective,
                "loss_l2": self.l2_penalty().to(loss_objective.device),
                "accuracy": accuracy,
                "num_valid": num_valid,
                **extra,
            },
            batch_size=[],
        )


def _check_tolerance(value: object) -> float | tuple[float, ...]:
    """``accuracy_tolerance``: a float > 0 or a non-empty sequence of them."""
    items = value if isinstance(value, (list, tuple)) else [value]
    ok = bool(items) and all(
        isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v > 0
        for v in items
    )
    if not ok:
        raise ValueError(
            f"accuracy_tolerance must be a float > 0 or a sequence of them (one per action "
            f"dimension), got {value!r}"
        )
    if isinstance(value, (list, tuple)):
        return tuple(float(v) for v in value)
    return float(value)
