"""The mixture head of continuous policies (beyond the paper): a mixture density network.

A single Gaussian fitted by likelihood to a multi-modal expert puts its mean between the
modes. The SE(2) expert drives at ``v_max`` on a straight, or turns in place at ``v = 0``;
a Gaussian's mean then sits at half speed while half turning, which is neither. The mixture
head (Bishop 1994, "Mixture density networks") writes, from the features ``f`` ``[*B, H]``,

- ``"logits"`` ``[*B, K]``: the logits of a categorical over ``K`` components,
  ``π = softmax(logits)``;
- ``"loc"`` ``[*B, K, A]``: each component's mean, tanh-squashed onto the action box as
  the Gaussian head's (``loc_k = mid + half · tanh(W_k f + b_k)``);
- ``"scale"`` ``[*B, K, A]``: each component's standard deviation,
  ``half · exp(log_std_k)`` with a state-dependent ``log_std_k`` kept inside
  ``[LOG_STD_MIN, LOG_STD_MAX]``,

and the policy's distribution is :class:`ClampedMixture`:

    p(a) = Σ_k π_k Π_{i<A} N(a_i; loc_ki, scale_ki²)

Its greedy action (TorchRL's ``DETERMINISTIC``) is the mean of the most probable
component, not the mixture mean, which would average the modes again; a sampled action
(``RANDOM``) draws a component ``k ~ π``, then ``a ~ N(loc_k, scale_k²)``, clipped to the
box. :func:`mixture_log_prob` is ``log p(a)``, by a log-sum-exp over the components; the
DAgger loss's ``objective="mixture_nll"`` is its negative.

:class:`AnchoredMixtureHead` is the same mixture with one component per given action
(``anchors`` ``[K, A]``, e.g. the SE(2) env's seven motion primitives): component ``k``'s
mean is ``anchor_k`` plus a bounded, state-dependent residual,

    loc_k = anchor_k + bound · tanh(R_k f + c_k),

with ``R`` and ``c`` zero at initialisation, so every mean starts exactly on its anchor.
``bound`` ``[A]`` is, in each dimension, half the smallest gap between two anchors'
different coordinates there (:func:`residual_bounds`), so no mean can reach another
anchor: the components cannot trade places. The categorical over the components is then
a classifier over the anchors, and the residual moves a mean off its anchor only as far
as the labels pull it.

Its objective, :func:`anchored_log_prob`, does not leave the component latent: a label's
component is its nearest anchor ``k*`` (in half-ranges of the box), and the term is
``log π_k* + log N(a; loc_k*, scale_k*²)``, the log-likelihood of the pair (component,
action), a lower bound on :func:`mixture_log_prob`. Each label then moves only its own
component's mean, and a label that is an anchor itself (``SE2LatticeExpert``'s
``"expert_action"``, a primitive's ``(v, ω)``) leaves that mean on the anchor exactly:
the residual's gradient is zero there. Under the latent mixture's likelihood every label
also pulls, by its small responsibility, on the other components' means; an adaptive
optimiser such as Adam scales those small, consistent pulls up, and the means drift off
their anchors (docs/se2.md, "The continuous head, trained").
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = [
    "ANCHORED_LOG_STD_MIN",
    "LOG_STD_MAX",
    "LOG_STD_MIN",
    "MIXTURE_COMPONENTS",
    "AnchoredMixtureHead",
    "ClampedMixture",
    "MixtureHead",
    "anchored_log_prob",
    "diagonal_gaussian_nll",
    "greedy_component_mean",
    "mixture_log_prob",
    "nearest_anchor",
    "residual_bounds",
]

MIXTURE_COMPONENTS = 5
"""Default ``K``: more than the SE(2) expert's three plain modes (straight at ``v_max``,
turn left or right in place), so arcs between them can have their own component."""

LOG_STD_MIN = -3.0
"""Lower bound of a component's ``log_std`` (``scale >= e^-3 ≈ 0.05`` half-ranges: 0.025 m/s
and 0.078 rad/s on the SE(2) box, below the 0.1 agreement tolerance). The expert repeats
exact values (``v = v_max`` on a straight, ``v = 0`` turning in place, 92 % of its ``v``
labels in the short DAgger test): an unbounded component shrinks onto one of them and the
likelihood grows without bound from that one dimension while the other (``ω``) stays
unfitted. With the floor at -5 that test's greedy agreement stayed at 1 % after 60
updates; at -3 it reached 47 % (the Gaussian head: 21 %). One seed, not tuned."""

LOG_STD_MAX = 0.0
"""Upper bound of a component's ``log_std``: a component wider than the half-range of the
box says nothing about the action."""

_LOG_STD_INIT = -1.0  # as the Gaussian head's: scale starts at e^-1 ≈ 0.37 half-ranges
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def diagonal_gaussian_nll(
    value: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor
) -> torch.Tensor:
    """``-log N(value; loc, diag(scale²))``, summed over the last dim.

    ``Σ_i (value_i − loc_i)² / (2 scale_i²) + log scale_i + ½ log 2π``.

    Args:
        value, loc, scale: broadcastable tensors ``[*S, A]`` (``scale > 0``).

    Returns:
        ``[*S]``, nats.

    >>> float(diagonal_gaussian_nll(torch.zeros(2), torch.zeros(2), torch.ones(2)))  # log 2π
    1.8378770351409912
    """
    return (0.5 * ((value - loc) / scale).pow(2) + scale.log() + _HALF_LOG_2PI).sum(-1)


def mixture_log_prob(
    logits: torch.Tensor, loc: torch.Tensor, scale: torch.Tensor, value: torch.Tensor
) -> torch.Tensor:
    """``log Σ_k softmax(logits)_k N(value; loc_k, diag(scale_k²))``, by log-sum-exp.

    Args:
        logits: ``[*B, K]``, the components' unnormalised log-weights.
        loc: ``[*B, K, A]``, the components' means.
        scale: ``[*B, K, A]`` (> 0), their standard deviations.
        value: ``[*B, A]``, the action scored.

    Returns:
        ``[*B]``, nats. With ``K = 1`` it is exactly ``-diagonal_gaussian_nll(value, loc[..., 0, :],
        scale[..., 0, :])`` (the log-weight of a single component is exactly 0).

    >>> lp = mixture_log_prob(torch.zeros(2), torch.zeros(2, 1), torch.ones(2, 1), torch.zeros(1))
    >>> round(float(lp), 4) == round(-0.5 * math.log(2 * math.pi), 4)
    True
    """
    log_weights = torch.log_softmax(logits, dim=-1)
    log_density = -diagonal_gaussian_nll(value.unsqueeze(-2), loc, scale)  # [*B, K]
    return torch.logsumexp(log_weights + log_density, dim=-1)


def nearest_anchor(
    value: torch.Tensor, anchors: torch.Tensor, half_range: torch.Tensor
) -> torch.Tensor:
    """The index of the anchor nearest ``value``, in Euclidean distance measured in
    half-ranges of the box (so that ``v`` and ``ω`` weigh alike); ties go to the lowest
    index.

    Args:
        value: ``[*B, A]``. anchors: ``[K, A]``. half_range: ``[A]`` (> 0).

    Returns:
        ``[*B]`` int64.

    >>> nearest_anchor(torch.tensor([[0.9, 0.1], [0.5, 0.5]]),
    ...                torch.tensor([[1.0, 0.0], [0.0, 1.0]]), torch.ones(2))
    tensor([0, 0])
    """
    gap = (value.unsqueeze(-2) - anchors) / half_range  # [*B, K, A]
    return gap.pow(2).sum(-1).argmin(-1)


def anchored_log_prob(
    logits: torch.Tensor,
    loc: torch.Tensor,
    scale: torch.Tensor,
    value: torch.Tensor,
    anchors: torch.Tensor,
    half_range: torch.Tensor,
) -> torch.Tensor:
    """``log π_k* + log N(value; loc_k*, diag(scale_k*²))``, ``k*`` the
    :func:`nearest_anchor` of ``value`` (module doc): the log-likelihood of the component
    and the action together, ``<= mixture_log_prob(logits, loc, scale, value)``.

    Args:
        logits: ``[*B, K]``. loc, scale: ``[*B, K, A]`` (``scale > 0``).
        value: ``[*B, A]``. anchors: ``[K, A]``. half_range: ``[A]``.

    Returns:
        ``[*B]``, nats.

    >>> lp = anchored_log_prob(torch.zeros(2), torch.tensor([[0.0], [1.0]]), torch.ones(2, 1),
    ...                        torch.zeros(1), torch.tensor([[0.0], [1.0]]), torch.ones(1))
    >>> round(float(lp), 4) == round(math.log(0.5) - 0.5 * math.log(2 * math.pi), 4)
    True
    """
    k = nearest_anchor(value, anchors, half_range)  # [*B]
    log_weight = torch.log_softmax(logits, dim=-1).gather(-1, k.unsqueeze(-1)).squeeze(-1)
    index = k[..., None, None].expand(*loc.shape[:-2], 1, loc.shape[-1])
    own_loc = loc.gather(-2, index).squeeze(-2)
    own_scale = scale.expand_as(loc).gather(-2, index).squeeze(-2)
    return log_weight - diagonal_gaussian_nll(value, own_loc, own_scale)


def greedy_component_mean(logits: torch.Tensor, loc: torch.Tensor) -> torch.Tensor:
    """The mean of the most probable component: ``loc[..., argmax_k logits_k, :]``.

    Ties go to the lowest component index (``torch.argmax``'s rule).

    Args:
        logits: ``[*B, K]``. loc: ``[*B, K, A]``.

    Returns:
        ``[*B, A]``.

    >>> greedy_component_mean(torch.tensor([0.0, 2.0]), torch.tensor([[1.0, 0.0], [0.0, 1.0]]))
    tensor([0., 1.])
    """
    index = logits.argmax(-1)[..., None, None].expand(*loc.shape[:-2], 1, loc.shape[-1])
    return loc.gather(-2, index).squeeze(-2)


class ClampedMixture(torch.distributions.MixtureSameFamily):
    """A mixture of ``K`` diagonal Gaussians over ``[A]`` whose draws are clipped to a box.

    ``sample()`` draws a component ``k ~ Categorical(logits)`` and then
    ``N(loc_k, scale_k²)``, clipped to ``[low, high]`` in each dimension;
    ``deterministic_sample`` (TorchRL's ``DETERMINISTIC`` exploration) and ``mode`` are the
    most probable component's mean (:func:`greedy_component_mean`), clipped the same way;
    ``mean`` stays the mixture mean ``Σ_k π_k loc_k``. ``log_prob(a)`` ``[*B]`` is
    :func:`mixture_log_prob` (the density at ``a``; for a clipped draw on the boundary, the
    density there, not the clipped mass). There is no reparametrised sample (the component
    draw is discrete).

    Args:
        logits: ``[*B, K]``. loc, scale: ``[*B, K, A]`` (``scale > 0``).

    Keyword Args:
        low, high: ``[A]``, the box.

    >>> d = ClampedMixture(torch.tensor([0.0, 1.0]), torch.tensor([[0.5, 0.0], [0.0, 1.0]]),
    ...                    torch.ones(2, 2), low=torch.tensor([0.0, -1.0]), high=torch.ones(2))
    >>> d.deterministic_sample.tolist(), d.sample().shape, d.log_prob(torch.zeros(2)).shape
    ([0.0, 1.0], torch.Size([2]), torch.Size([]))
    """

    def __init__(
        self,
        logits: torch.Tensor,
        loc: torch.Tensor,
        scale: torch.Tensor,
        *,
        low: torch.Tensor,
        high: torch.Tensor,
    ) -> None:
        scale = scale.expand_as(loc)
        super().__init__(
            torch.distributions.Categorical(logits=logits, validate_args=False),
            torch.distributions.Independent(
                torch.distributions.Normal(loc, scale, validate_args=False), 1
            ),
            validate_args=False,
        )
        self.logits, self.loc, self.scale = logits, loc, scale
        self.low = torch.as_tensor(low, dtype=loc.dtype, device=loc.device)
        self.high = torch.as_tensor(high, dtype=loc.dtype, device=loc.device)

    def _clip(self, value: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(value, self.high), self.low)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        return self._clip(super().sample(torch.Size(sample_shape)))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The most probable component's mean, clipped to the box (the greedy action)."""
        return self._clip(greedy_component_mean(self.logits, self.loc))

    @property
    def mode(self) -> torch.Tensor:
        """As :attr:`deterministic_sample` (the density's mode where the components are
        apart; the exact mode of a mixture has no closed form)."""
        return self.deterministic_sample

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return mixture_log_prob(self.logits, self.loc, self.scale, value)


class MixtureHead(nn.Module):
    """``features [*B, H] -> (logits [*B, K], loc [*B, K, A], scale [*B, K, A])`` on a box.

    Three linear maps of the features: the component logits; the means, tanh-squashed onto
    ``[low, high]`` (``loc = mid + half · tanh(·)``, as the Gaussian head's); the log
    standard deviations, squashed into ``[LOG_STD_MIN, LOG_STD_MAX]`` by a sigmoid, with
    ``scale = half · exp(log_std)``.

    Args:
        hidden: ``H``. components: ``K``. low, high: ``[A]`` float tensors, ``high > low``.

    >>> head = MixtureHead(8, 3, torch.zeros(2), torch.ones(2))
    >>> [tuple(t.shape) for t in head(torch.randn(4, 8))]
    [(4, 3), (4, 3, 2), (4, 3, 2)]
    """

    def __init__(self, hidden: int, components: int, low: torch.Tensor, high: torch.Tensor):
        super().__init__()
        self.components, self.action_dim = int(components), int(low.numel())
        width = self.components * self.action_dim
        self.logits = nn.Linear(hidden, self.components)
        self.loc = nn.Linear(hidden, width)
        self.log_std = nn.Linear(hidden, width)
        with torch.no_grad():
            # Spread the components' initial means over the box: with nn.Linear's small
            # default bias they would start on top of one another, and components that
            # start alike get alike gradients and stay alike.
            self.loc.bias.uniform_(-1.0, 1.0)
            # log_std starts near _LOG_STD_INIT (exactly there for zero features).
            fraction = (_LOG_STD_INIT - LOG_STD_MIN) / (LOG_STD_MAX - LOG_STD_MIN)
            self.log_std.bias.fill_(math.log(fraction / (1.0 - fraction)))
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(
        self, features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shape = (*features.shape[:-1], self.components, self.action_dim)
        loc = self.center + self.half_range * torch.tanh(self.loc(features).reshape(shape))
        unit = torch.sigmoid(self.log_std(features).reshape(shape))
        log_std = LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * unit
        return self.logits(features), loc, self.half_range * log_std.exp()


ANCHORED_LOG_STD_MIN = -12.0
"""Lower bound, and start, of an :class:`AnchoredMixtureHead` component's ``log_std``
(``scale >= e^-12 ≈ 6e-6`` half-ranges: 3e-6 m/s and 1e-5 rad/s on the SE(2) box).

- *Why this low.* The free mixture needs its floor at ``LOG_STD_MIN`` (-3) because a
  latent component can win the responsibilities from one exactly repeated dimension
  alone; under ``"anchored_nll"`` the component is the label's nearest anchor, not latent,
  so that cannot happen. A sampled action should stay as close to its primitive as the
  lattice expert's plan check does (``plan_tolerance``, 1e-3 m and rad): a heading that
  strays further makes the expert search again from a pose off the primitives' lattice.
  At this floor a sampled ``ω`` turns the robot 5e-6 rad per 0.5-s step, so a random
  walk of 1,500 steps strays about 2e-4 rad. At -7 (0.0014 rad/s) it strays past the
  tolerance within a few steps, and two LSTMs trained so reached 22 and 52 % of the interp
  cul-de-sacs; at -3 (0.078 rad/s) an LSTM reached 46 % (docs/se2.md).
- *Why it starts there.* A label on its anchor pulls the scale toward the floor. Started
  at the mixture's e^-1, that pull takes about as many Adam steps as a 300,000-frame run
  has, with the sampled actions off the primitives meanwhile; and under a state-dependent
  scale it also steered the features, so that an LSTM of seed 0 trained by DAgger ended
  with near-uniform logits (0 % of the interp cul-de-sacs, docs/se2.md). A label off its
  anchor pulls the scale up from the floor instead, at the optimiser's pace."""


def residual_bounds(anchors: torch.Tensor, half_range: torch.Tensor) -> torch.Tensor:
    """``[A]``: in each dimension, half the smallest gap between two different anchor
    coordinates, or ``half_range`` there where all anchors share one coordinate.

    A mean within this bound of its own anchor stays at least half a gap from every other
    anchor, which differs from its own by at least a full gap in some dimension (a
    saturated ``tanh`` can put it on the midpoint, no further).

    Args:
        anchors: ``[K, A]``. half_range: ``[A]``.

    >>> residual_bounds(torch.tensor([[1.0, 0.0], [1.0, 0.5], [0.0, -1.0]]), torch.ones(2))
    tensor([0.5000, 0.2500])
    """
    bounds = half_range.clone().to(anchors.dtype)
    for d in range(anchors.shape[1]):
        values = torch.unique(anchors[:, d])  # sorted
        if values.numel() > 1:
            bounds[d] = (values[1:] - values[:-1]).min() / 2
    return bounds


class AnchoredMixtureHead(nn.Module):
    """``features [*B, H] -> (logits [*B, K], loc [*B, K, A], scale [*B, K, A])``, one
    component per anchor (module doc).

    ``loc_k = anchor_k + bound · tanh(R_k f + c_k)``, with ``R``, ``c`` zero at
    initialisation (every mean starts exactly on its anchor) and ``bound`` the
:func:`residual_bounds` of the anchors; the logits as :class:`MixtureHead`'s; the
    scales ``half · exp(log_std_k)``, one learned ``log_std`` per component and dimension
    (state-independent, as the Gaussian head's), clamped to
    ``[ANCHORED_LOG_STD_MIN, LOG_STD_MAX]`` and starting on the floor. A mean may leave the box near an anchor on its edge (the
    straight primitive's ``v = v_max``); :class:`ClampedMixture` clips the action.

    The residuals are a linear map of the features *detached*: only the logits' gradient
    reaches the layers below, so the classifier over the anchors owns the features.

    Args:
        hidden: ``H``.
        anchors: ``[K, A]``, each inside ``[low, high]``.
        low, high: ``[A]`` float tensors, ``high > low``.

    Raises:
        ValueError: for anchors that are not ``[K, A]`` (``K >= 1``), not finite, outside
            the box, or repeated.

    >>> head = AnchoredMixtureHead(8, torch.tensor([[1.0, 0.0], [0.0, 1.0]]),
    ...                            torch.tensor([0.0, -1.0]), torch.ones(2))
    >>> logits, loc, scale = head(torch.randn(4, 8))
    >>> loc[0].tolist()  # exactly the anchors before any training
    [[1.0, 0.0], [0.0, 1.0]]
    """

    def __init__(self, hidden: int, anchors: torch.Tensor, low: torch.Tensor,
                 high: torch.Tensor) -> None:
        super().__init__()
        anchors = torch.as_tensor(anchors, dtype=torch.float32)
        if anchors.ndim != 2 or anchors.shape[0] < 1 or anchors.shape[1] != low.numel():
            raise ValueError(
                f"anchors must be [K, A] with K >= 1 and A = {low.numel()} (the action's "
                f"dimension), got shape {list(anchors.shape)}"
            )
        outside = ~torch.isfinite(anchors).all(-1) | (anchors < low).any(-1) | (anchors > high).any(-1)
        if bool(outside.any()):
            raise ValueError(
                f"anchors must lie inside the action box [{low.tolist()}, {high.tolist()}], "
                f"got {anchors[outside].tolist()} (rows {outside.nonzero().flatten().tolist()})"
            )
        if torch.unique(anchors, dim=0).shape[0] != anchors.shape[0]:
            raise ValueError(f"anchors must be distinct, got {anchors.tolist()}")
        self.components, self.action_dim = int(anchors.shape[0]), int(anchors.shape[1])
        width = self.components * self.action_dim
        self.logits = nn.Linear(hidden, self.components)
        self.residual = nn.Linear(hidden, width)
        self.log_std = nn.Parameter(torch.full((self.components, self.action_dim),
                                               ANCHORED_LOG_STD_MIN))
        with torch.no_grad():
            self.residual.weight.zero_()
            self.residual.bias.zero_()
        self.register_buffer("anchors", anchors.clone())
        self.register_buffer("half_range", (high - low) / 2)
        self.register_buffer("bound", residual_bounds(anchors, self.half_range))

    def forward(
        self, features: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        shape = (*features.shape[:-1], self.components, self.action_dim)
        # the residuals are read off the features but do not shape them: the classifier's
        # cross-entropy alone does (class doc)
        offset = torch.tanh(self.residual(features.detach()).reshape(shape))
        loc = self.anchors + self.bound * offset
        log_std = self.log_std.clamp(ANCHORED_LOG_STD_MIN, LOG_STD_MAX)
        scale = (self.half_range * log_std.exp()).expand(shape)
        return self.logits(features), loc, scale
