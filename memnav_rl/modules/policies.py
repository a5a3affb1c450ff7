"""The paper's four policies (§IV, §VII-B) as TorchRL actors: FF, LSTM, DNC, regularized DNC.

Every policy reads ``"observation"`` ``[*B, 145]`` (+ ``"is_init"`` and its recurrent state),
writes ``"features"`` ``[*B, 128]`` (the last upstream layer Ψ), ``"logits"`` ``[*B, 4]``
(the linear readout) and ``"action"`` ``[*B]`` int64, drawn from ``Categorical(logits)``
under TorchRL's ``RANDOM`` exploration type and the argmax under ``DETERMINISTIC``; with
``return_log_prob=True`` also ``"action_log_prob"`` ``[*B]`` (what PPO-style losses read).
Every key can be renamed (:func:`make_policy`'s ``*_key`` arguments);
:func:`recurrent_state_keys` lists a model's state keys and refuses two recurrent modules
that would share one.

Architectures (hidden width H = 128, ReLU after every fully connected layer):

- ``"ff"``: obs → FC H → FC H → FC H = features → linear readout. No recurrent state.
- ``"lstm"``: obs → FC H → FC H → LSTM H (:class:`~memnav_rl.modules.lstm.LSTMCore`, torchrl's
  ``LSTMModule``) = features → readout.
- ``"dnc"``: obs → FC H → FC H → :class:`~memnav_rl.modules.dnc.DNCModule` (LSTM H controller
  + N × W memory, R read heads, one write head) → FC H over ``[h_t, r_t]`` = features → readout.
- ``"dnc_reg"``: ``"dnc"`` with an L2 penalty λ = 0.1 on the parameters that use or update the
  memory and the LSTM: the controller LSTM, the interface layer and the fourth FC layer.

Beyond the paper (same FC H → FC H front, same H-wide features, no L2 group):

- ``"gru"``: obs → FC H → FC H → GRU H (:class:`~memnav_rl.modules.gru.GRUCore`, torchrl's
  ``GRUModule``) = features → readout.
- ``"transformer"``: obs → FC H → FC H →
  :class:`~memnav_rl.modules.transformer.WindowTransformerModule` (causal, over the last
  K = ``context`` steps) → FC H = features → readout.
- ``"lru"``: obs → FC H → FC H → :class:`~memnav_rl.modules.lru.LRUModule` (diagonal
  complex linear recurrence, S = ``state_size``) → FC H = features → readout.

Each arch is one entry of a registry (name → builder, extra kwargs, state keys); every core
follows the recurrent-core protocol of :mod:`memnav_rl.modules._recurrent_core`.

Action heads (``make_policy(..., action=...)``, beyond the paper: for the velocity-actuated
SE(2) robot of ``memnav_rl.envs.SE2NavEnv``):

- ``"discrete"`` (default): the linear readout gives ``"logits"`` ``[*B, A]``; the action
  is ``Categorical(logits)`` as above.
- ``"continuous"``: the readout gives ``"loc"`` ``[*B, A]``, the tanh-squashed linear
  readout mapped onto the box ``[action_low, action_high]``
  (``loc = mid + half · tanh(W f + b)``), and ``"scale"`` ``[*B, A]``,
  ``half · exp(log_std)`` with one learned, state-independent ``log_std`` per dimension.
  The action is ``loc`` under ``DETERMINISTIC`` and a draw of ``N(loc, scale²)`` clipped
  to the box under ``RANDOM`` (:class:`ClampedNormal`), so it always lies inside the
  env's ``Bounded`` spec. This is ``continuous_head="gaussian"``, the default.
- ``"continuous"`` with ``continuous_head="mixture"``: a mixture density network
  (:mod:`memnav_rl.modules.mixture`), for experts whose actions have several modes (the
  SE(2) expert drives at ``v_max`` or turns in place at ``v = 0``; one Gaussian's mean
  would average them). The readout gives ``"logits"`` ``[*B, K]`` over ``K = components``
  components, and each component's ``"loc"`` ``[*B, K, A]`` (squashed onto the box as
  above) and ``"scale"`` ``[*B, K, A]`` (state-dependent). The action is the most probable
  component's ``loc`` under ``DETERMINISTIC`` and, under ``RANDOM``, a component drawn
  from ``softmax(logits)`` and then a draw of its Gaussian, clipped to the box
  (:class:`~memnav_rl.modules.mixture.ClampedMixture`).
- ``"continuous"`` with ``continuous_head="anchored"``: the same mixture with one component
  per given action (``anchors`` ``[K, A]``, e.g. an env's motion primitives), each mean its
  anchor plus a bounded residual that starts at zero
  (:class:`~memnav_rl.modules.mixture.AnchoredMixtureHead`): a categorical over the anchors
  with a Gaussian residual each, same keys and distribution as the mixture's.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.nn.probabilistic import interaction_type, set_interaction_type
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded as BoundedSpec
from torchrl.data import Categorical as CategoricalSpec
from torchrl.envs.transforms import Compose, TensorDictPrimer
from torchrl.modules import GRUModule, LSTMModule, ProbabilisticActor

from memnav_rl.modules._direct_call import direct_chain, run_chain
from memnav_rl.modules._recurrent_core import (
    IS_INIT_KEY,
    _check_key,
    _CoreProtocol,
    _key_tuple,
)
from memnav_rl.modules.dnc import DNCModule
from memnav_rl.modules.gru import GRU_KEYS, GRUCore
from memnav_rl.modules.lru import LRUModule
from memnav_rl.modules.lstm import LSTM_KEYS, LSTMCore
from memnav_rl.modules.memory import _positive_int
from memnav_rl.modules.mixture import (
    MIXTURE_COMPONENTS,
    AnchoredMixtureHead,
    ClampedMixture,
    MixtureHead,
)
from memnav_rl.modules.transformer import WindowTransformerModule

ACTION_HEADS: tuple[str, ...] = ("discrete", "continuous")
"""The accepted ``action`` values of :func:`make_policy` (module doc, "Action heads")."""

CONTINUOUS_HEADS: tuple[str, ...] = ("gaussian", "mixture", "anchored")
"""The accepted ``continuous_head`` values of :func:`make_policy` for ``action="continuous"``:
one diagonal Gaussian, a mixture of ``components`` of them, or a mixture with one component
per anchor (module doc, "Action heads")."""

_MIXTURE_HEADS = ("mixture", "anchored")  # heads whose distribution is a ClampedMixture

LOG_STD_INIT = -1.0
"""Initial ``log_std`` of the continuous head: ``scale`` starts at ``e^-1 ≈ 0.37`` of each
dimension's half-range."""

L2_LAMBDA = 0.1
"""λ of the regularized DNC's L2 penalty (paper §VII-B)."""

FEATURES_KEY = "features"
LOGITS_KEY = "logits"
LOC_KEY = "loc"
SCALE_KEY = "scale"

_KEY_DEFAULTS: dict[str, Any] = {
    "observation_key": "observation",
    "features_key": FEATURES_KEY,
    "logits_key": LOGITS_KEY,
    "loc_key": LOC_KEY,
    "scale_key": SCALE_KEY,
    "action_key": "action",
    "log_prob_key": None,
    "hidden_key": "hidden",
    "state_key": None,
    "is_init_key": IS_INIT_KEY,
}
"""``make_policy``'s key arguments and their defaults (``None``: derived, see its doc)."""


def _module_state_keys(module: nn.Module) -> list[NestedKey]:
    """The state keys a recurrent module reads (empty for any other module)."""
    if isinstance(module, _CoreProtocol):
        return list(module.state_keys)
    # torchrl's own modules, as a user may put them in a model
    if isinstance(module, LSTMModule):
        return list(module.in_keys[1:3])
    if isinstance(module, GRUModule):
        return list(module.in_keys[1:2])
    return []


def recurrent_state_keys(module: nn.Module) -> list[NestedKey]:
    """Every recurrent state key of ``module`` and its submodules; refuses shared keys.

    Walks ``module.modules()`` for the memory cores (every core on the recurrent-core
    protocol, and torchrl's own ``LSTMModule`` and ``GRUModule``) and collects the keys each
    reads its state from (the updates go to ``("next", *key)``). Two distinct recurrent
    modules keeping state under one key would overwrite each other's state silently;
    that raises ``ValueError`` naming both modules and the key. The same module reached
    twice (shared weights) is counted once.

    Returns:
        The state keys, each as a tuple, in module order.

    >>> from tensordict.nn import TensorDictSequential
    >>> a = DNCModule(4, 8, 5, 4, 1, in_key="x", out_key="ya", state_key="dnc_a")
    >>> b = DNCModule(4, 8, 5, 4, 1, in_key="x", out_key="yb", state_key="dnc_b")
    >>> len(recurrent_state_keys(TensorDictSequential(a, b)))
    18
    """
    owner: dict[tuple[str, ...], tuple[str, nn.Module]] = {}
    seen: set[int] = set()
    for name, sub in module.named_modules():
        if id(sub) in seen:
            continue
        seen.add(id(sub))
        for key in _module_state_keys(sub):
            key = _key_tuple(key)
            if key in owner and owner[key][1] is not sub:
                raise ValueError(
                    f"recurrent modules {owner[key][0] or 'the root'!r} "
                    f"({type(owner[key][1]).__name__}) and {name or 'the root'!r} "
                    f"({type(sub).__name__}) both keep state under {key!r}: each would "
                    "overwrite the other's. Give each its own state key (DNCModule(..., "
                    "state_key=...), make_policy(..., state_key=...), or LSTMModule's in_keys)"
                )
            owner[key] = (name, sub)
    return list(owner)


class _ObservationLayer(nn.Linear):
    """The first fully connected layer; checks the observation width before applying."""

    def __init__(self, in_features: int, out_features: int, key: NestedKey = "observation"):
        super().__init__(in_features, out_features)
        self.key = key

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.in_features:
            raise ValueError(
                f"{self.key!r} has last dim {observation.shape[-1]} (shape "
                f"{tuple(observation.shape)}), expected obs_dim={self.in_features}"
            )
        if observation.dtype != self.weight.dtype:
            raise TypeError(
                f"{self.key!r} is {observation.dtype} but the policy's parameters are "
                f"{self.weight.dtype}: build the env with the policy's dtype "
                f"(GridNavEnv(..., dtype={self.weight.dtype})), append TorchRL's "
                f"DTypeCastTransform to an env built elsewhere, or cast the policy with "
                f"policy.to({observation.dtype})"
            )
        return super().forward(observation)


class _PrimerOwnedByPolicy:
    """Mixin hiding a recurrent submodule's ``make_tensordict_primer`` from module walks.

    TorchRL's ``get_primers_from_module`` (used by the collectors'
    ``auto_register_policy_transforms``) calls ``make_tensordict_primer`` on every submodule
    that has one. The policy itself provides it, so its recurrent core must not, or the env
    would get the same primer twice. The core's own method stays reachable through its
    class (``MemoryPolicy.make_tensordict_primer`` calls it that way).
    """

    @property
    def make_tensordict_primer(self):  # type: ignore[override]
        raise AttributeError("the policy owns this module's primer")


class _PolicyLSTMModule(_PrimerOwnedByPolicy, LSTMCore):
    """:class:`~memnav_rl.modules.lstm.LSTMCore` whose primer the :class:`MemoryPolicy` gives."""


class _PolicyDNCModule(_PrimerOwnedByPolicy, DNCModule):
    """:class:`DNCModule` whose primer is given by the enclosing :class:`MemoryPolicy`."""


class _PolicyGRUModule(_PrimerOwnedByPolicy, GRUCore):
    """:class:`~memnav_rl.modules.gru.GRUCore` whose primer the :class:`MemoryPolicy` gives."""


class _PolicyTransformerModule(_PrimerOwnedByPolicy, WindowTransformerModule):
    """:class:`~memnav_rl.modules.transformer.WindowTransformerModule`, primer by the policy."""


class _PolicyLRUModule(_PrimerOwnedByPolicy, LRUModule):
    """:class:`~memnav_rl.modules.lru.LRUModule` whose primer the :class:`MemoryPolicy` gives."""


def _core_primer(module: nn.Module) -> TensorDictPrimer:
    """The primer of a recurrent core, with the dtype and device of its parameters: the
    core's own method, behind the mixin that hides it from torchrl's module walk."""
    return super(_PrimerOwnedByPolicy, module).make_tensordict_primer()


def _mlp(
    in_features: int, hidden: int, layers: int, first: nn.Linear | None = None
) -> nn.Sequential:
    """``layers`` fully connected layers of width ``hidden``, each followed by ReLU."""
    mods: list[nn.Module] = []
    for i in range(layers):
        lin = (
            first
            if (i == 0 and first is not None)
            else nn.Linear(in_features if i == 0 else hidden, hidden)
        )
        mods += [lin, nn.ReLU()]
    return nn.Sequential(*mods)


class ClampedNormal(torch.distributions.Normal):
    """A diagonal Gaussian ``N(loc, scale²)`` over the last dim whose draws are clipped to a box.

    The continuous head's distribution: ``sample()``/``rsample()`` draw from the Gaussian
    and clip each dimension to ``[low, high]`` (the clipped draw keeps its gradient inside
    the box); ``deterministic_sample`` (TorchRL's ``DETERMINISTIC`` exploration) and
    ``mode`` are ``loc`` clipped the same way. ``log_prob(a)`` ``[*B]`` is the Gaussian's
    log-density at ``a`` summed over the last dim (for a clipped draw on the boundary,
    the density there, not the clipped mass).

    >>> d = ClampedNormal(torch.tensor([0.5, 0.0]), torch.tensor([1.0, 1.0]),
    ...                   low=torch.tensor([0.0, -1.0]), high=torch.tensor([1.0, 1.0]))
    >>> d.deterministic_sample.tolist(), d.log_prob(torch.tensor([0.5, 0.0])).shape
    ([0.5, 0.0], torch.Size([]))
    """

    def __init__(
        self, loc: torch.Tensor, scale: torch.Tensor, *, low: torch.Tensor, high: torch.Tensor
    ) -> None:
        super().__init__(loc, scale, validate_args=False)
        self.low = torch.as_tensor(low, dtype=self.loc.dtype, device=self.loc.device)
        self.high = torch.as_tensor(high, dtype=self.loc.dtype, device=self.loc.device)

    def _clip(self, value: torch.Tensor) -> torch.Tensor:
        return torch.maximum(torch.minimum(value, self.high), self.low)

    def sample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        return self._clip(super().sample(torch.Size(sample_shape)))

    def rsample(self, sample_shape: torch.Size | tuple[int, ...] = ()) -> torch.Tensor:
        return self._clip(super().rsample(torch.Size(sample_shape)))

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """``loc`` clipped to the box (the action under ``DETERMINISTIC``)."""
        return self._clip(self.loc)

    @property
    def mode(self) -> torch.Tensor:
        return self._clip(self.loc)

    def log_prob(self, value: torch.Tensor) -> torch.Tensor:
        return super().log_prob(value).sum(-1)

    def entropy(self) -> torch.Tensor:
        return super().entropy().sum(-1)


class _ContinuousHead(nn.Module):
    """``features [*B, H] -> (loc, scale)``, each ``[*B, A]``: the tanh-squashed linear
    readout on the box and ``half · exp(log_std)`` (module doc, "Action heads")."""

    def __init__(self, hidden: int, low: torch.Tensor, high: torch.Tensor) -> None:
        super().__init__()
        self.linear = nn.Linear(hidden, low.numel())
        self.log_std = nn.Parameter(torch.full((low.numel(),), LOG_STD_INIT))
        self.register_buffer("center", (high + low) / 2)
        self.register_buffer("half_range", (high - low) / 2)

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc = self.center + self.half_range * torch.tanh(self.linear(features))
        scale = (self.half_range * self.log_std.exp()).expand_as(loc)
        return loc, scale


def _action_box(
    num_actions: int, low: object, high: object
) -> tuple[torch.Tensor, torch.Tensor]:
    """``action_low``/``action_high`` as float32 ``[A]`` tensors (default ``[-1, 1]^A``)."""
    def as_vector(name: str, value: object, default: float) -> torch.Tensor:
        if value is None:
            return torch.full((num_actions,), default)
        try:
            vec = torch.as_tensor(value, dtype=torch.float32).reshape(-1)
        except (TypeError, ValueError, RuntimeError) as err:
            raise ValueError(f"{name} must be a sequence of {num_actions} floats, got {value!r}") from err
        if vec.numel() == 1:
            vec = vec.expand(num_actions).clone()
        if vec.numel() != num_actions or not bool(torch.isfinite(vec).all()):
            raise ValueError(
                f"{name} must hold {num_actions} finite floats (one per action dimension, "
                f"num_actions={num_actions}), got {value!r}"
            )
        return vec

    lo = as_vector("action_low", low, -1.0)
    hi = as_vector("action_high", high, 1.0)
    if not bool((hi > lo).all()):
        raise ValueError(
            f"action_high must exceed action_low in every dimension, got action_low="
            f"{lo.tolist()} and action_high={hi.tolist()}"
        )
    return lo, hi


class MemoryPolicy(ProbabilisticActor):
    """A categorical actor over a backbone that writes ``"features"`` and ``"logits"``.

    With ``action="continuous"`` it is a :class:`ClampedNormal` actor over ``"loc"`` and
    ``"scale"`` instead, with a ``Bounded`` spec on ``[action_low, action_high]``; with
    ``continuous_head="mixture"`` or ``"anchored"`` too, a
    :class:`~memnav_rl.modules.mixture.ClampedMixture`
    actor over ``"logits"``, ``"loc"`` and ``"scale"`` (:attr:`continuous_head` says which;
    ``None`` for a discrete policy).
    Built by :func:`make_policy`; ``config`` holds the keyword arguments that rebuild it
    (``make_policy(**policy.config)``), ``arch`` its architecture name, ``recurrent``
    whether it carries state, :attr:`state_keys` the keys of that state,
    :attr:`intermediate_keys` the outputs of its inner layers (under ``hidden_key``, which
    training recomputes and :class:`WindowStateCollector` leaves out). ``l2_lambda`` and
    :meth:`regularized_parameters` give the L2 group (empty, λ = 0 for every arch but
    ``"dnc_reg"``); :meth:`penalty` is ``l2_lambda · Σ_θ ‖θ‖²`` over that group. With
    ``return_log_prob=True`` the actor also writes the log-probability of the action it
    took under ``log_prob_key`` (``"<action_key>_log_prob"`` by default).

    A call runs the backbone's layers without tensordict's per-layer wrappers
    (:mod:`memnav_rl.modules._direct_call`): the same values under the same keys, for
    less bookkeeping per call; ``policy.direct_backbone = False`` runs it through them.
    """

    direct_backbone: bool = True
    """Run the backbone's plain layers without their per-layer wrappers (same outputs)."""

    def __init__(
        self,
        backbone: TensorDictSequential,
        *,
        arch: str,
        config: dict[str, Any],
        num_actions: int,
        recurrent_modules: tuple[nn.Module, ...] = (),
        regularized: tuple[nn.Module, ...] = (),
        l2_lambda: float = 0.0,
        intermediate_keys: tuple[NestedKey, ...] = (),
        logits_key: NestedKey = LOGITS_KEY,
        action_key: NestedKey = "action",
        return_log_prob: bool = False,
        log_prob_key: NestedKey | None = None,
        action: str = "discrete",
        action_box: tuple[torch.Tensor, torch.Tensor] | None = None,
        loc_key: NestedKey = LOC_KEY,
        scale_key: NestedKey = SCALE_KEY,
        continuous_head: str | None = None,
    ) -> None:
        extra = {} if log_prob_key is None else {"log_prob_key": log_prob_key}
        if action == "continuous" and continuous_head in _MIXTURE_HEADS:
            low, high = action_box
            head = {
                "in_keys": {"logits": logits_key, "loc": loc_key, "scale": scale_key},
                "spec": BoundedSpec(low, high, (num_actions,), dtype=torch.float32),
                "distribution_class": ClampedMixture,
                "distribution_kwargs": {"low": low, "high": high},
            }
        elif action == "continuous":
            low, high = action_box
            head = {
                "in_keys": {"loc": loc_key, "scale": scale_key},
                "spec": BoundedSpec(low, high, (num_actions,), dtype=torch.float32),
                "distribution_class": ClampedNormal,
                "distribution_kwargs": {"low": low, "high": high},
            }
        else:
            head = {
                "in_keys": {"logits": logits_key},
                "spec": CategoricalSpec(num_actions),
                "distribution_class": torch.distributions.Categorical,
            }
        super().__init__(
            backbone,
            out_keys=[action_key],
            return_log_prob=bool(return_log_prob),
            **head,
            **extra,
        )
        self.action = action
        self.continuous_head = (continuous_head or "gaussian") if action == "continuous" else None
        self.arch = arch
        self.config = dict(config)
        self.l2_lambda = float(l2_lambda)
        self._recurrent_modules = recurrent_modules
        self._regularized_modules = regularized
        self.state_keys: list[NestedKey] = recurrent_state_keys(backbone)
        self.intermediate_keys: list[NestedKey] = list(intermediate_keys)

    def get_dist_params(
        self, tensordict: TensorDictBase, tensordict_out: TensorDictBase | None = None, **kwargs
    ) -> TensorDictBase:
        """The backbone's outputs (``"features"``, ``"logits"``, ...) written to ``tensordict``.

        ``ProbabilisticTensorDictSequential``'s, with the backbone run as one flat chain
        (:attr:`direct_backbone`) where nothing asks for the wrappers.
        """
        if not self.direct_backbone or tensordict_out is not None or kwargs:
            return super().get_dist_params(tensordict, tensordict_out, **kwargs)
        chain = self.__dict__.get("_direct_chain")
        if chain is None:
            chain = self.__dict__["_direct_chain"] = direct_chain(self.det_part)
        # the interaction type the deterministic part runs under, as the parent sets it
        kind = interaction_type()
        if kind is None:
            for module in reversed(list(self._module_iter())):
                if hasattr(module, "default_interaction_type"):
                    kind = module.default_interaction_type
                    break
            else:
                raise ValueError("Could not find a default interaction in the modules.")
        with set_interaction_type(kind):
            out = run_chain(*chain, tensordict)
            if out is not None:
                return out
        return super().get_dist_params(tensordict, tensordict_out, **kwargs)

    @property
    def recurrent(self) -> bool:
        """Whether the policy carries recurrent state between steps."""
        return bool(self._recurrent_modules)

    def make_tensordict_primer(self) -> TensorDictPrimer | Compose:
        """The primer adding this policy's zero recurrent state at reset.

        For ``"ff"`` it is an empty ``TensorDictPrimer`` (no state to add): appending it is
        a no-op, and the collectors' automatic registration skips it.
        """
        primers = [_core_primer(m) for m in self._recurrent_modules]
        if not primers:
            return TensorDictPrimer({}, expand_specs=True)
        return primers[0] if len(primers) == 1 else Compose(*primers)

    def regularized_named_parameters(self) -> list[tuple[str, nn.Parameter]]:
        """``(name, parameter)`` of the L2 group, in ``named_parameters()`` order."""
        members = {id(p) for m in self._regularized_modules for p in m.parameters()}
        return [(name, p) for name, p in self.named_parameters() if id(p) in members]

    def regularized_parameters(self) -> list[nn.Parameter]:
        """The parameters of the L2 group (empty unless ``arch == "dnc_reg"``)."""
        return [p for _, p in self.regularized_named_parameters()]

    def penalty(self) -> torch.Tensor:
        """The L2 penalty ``l2_lambda · Σ_θ ‖θ‖²`` over :meth:`regularized_parameters`."""
        params = self.regularized_parameters()
        first = next(self.parameters())
        total = torch.zeros((), dtype=first.dtype, device=first.device)
        for p in params:
            total = total + p.pow(2).sum()
        return self.l2_lambda * total


class _BuildContext(NamedTuple):
    """What every arch's builder gets from :func:`make_policy` (checked keys and sizes)."""

    arch: str
    obs_dim: int
    hidden: int
    first: nn.Linear
    """The first FC layer (built before the readout, so that a seed gives the same weights)."""
    observation_key: NestedKey
    features_key: NestedKey
    hidden_key: tuple[str, ...]
    state_keys: list[NestedKey]
    is_init_key: NestedKey

    @property
    def fc2_key(self) -> tuple[str, ...]:
        """The second FC layer's output, the memory core's input."""
        return (*self.hidden_key, "fc2")

    def front(self) -> TensorDictModule:
        """obs → FC H → FC H, written to :attr:`fc2_key`."""
        mlp = _mlp(self.obs_dim, self.hidden, 2, self.first)
        return TensorDictModule(mlp, [self.observation_key], [self.fc2_key])

    def fourth(self, core: nn.Module, core_key: NestedKey) -> TensorDictModule:
        """The FC H layer over a core's output (``core.output_size`` wide) = features."""
        layer = nn.Sequential(nn.Linear(core.output_size, self.hidden), nn.ReLU())
        return TensorDictModule(layer, [core_key], [self.features_key])


class _Backbone(NamedTuple):
    """An arch's layers from the observation to the features, and what the policy keeps."""

    modules: tuple[TensorDictModule, ...]
    recurrent: tuple[nn.Module, ...] = ()
    intermediate: tuple[NestedKey, ...] = ()
    regularized: tuple[nn.Module, ...] = ()
    l2_lambda: float = 0.0


class _Arch(NamedTuple):
    """One entry of the arch registry: what :func:`make_policy` needs to build ``arch``."""

    build: Callable[[_BuildContext, dict[str, Any]], _Backbone]
    kwargs: frozenset[str] = frozenset()
    """The extra keyword arguments the arch takes (see :func:`make_policy`)."""
    root_state: tuple[str, ...] = ()
    """State keys at the root by default (the LSTM's, the GRU's: torchrl's own keys)."""
    state_prefix: str | None = None
    """Default prefix of a state kept under one node (the DNC's, transformer's, LRU's)."""

    def state_keys(self, prefix: tuple[str, ...] | None) -> list[NestedKey]:
        """The state keys, under ``prefix`` where one is given."""
        if self.root_state:
            return [((*prefix, k) if prefix else k) for k in self.root_state]
        if self.state_prefix is not None:
            return [prefix or (self.state_prefix,)]
        return []


def _build_ff(ctx: _BuildContext, kwargs: dict[str, Any]) -> _Backbone:
    """obs → FC H → FC H → FC H = features."""
    mlp = _mlp(ctx.obs_dim, ctx.hidden, 3, ctx.first)
    return _Backbone((TensorDictModule(mlp, [ctx.observation_key], [ctx.features_key]),))


def _build_rnn(ctx: _BuildContext, core_class: type, **state_keys: Any) -> _Backbone:
    """obs → FC H → FC H → ``core_class`` H (torchrl's LSTM or GRU) = features."""
    fc = ctx.front()
    core = core_class(
        ctx.hidden,
        ctx.hidden,
        in_key=ctx.fc2_key,
        out_key=ctx.features_key,
        is_init_key=ctx.is_init_key,
        **state_keys,
    )
    return _Backbone((fc, core), (core,), (ctx.fc2_key,))


def _build_lstm(ctx: _BuildContext, kwargs: dict[str, Any]) -> _Backbone:
    """obs → FC H → FC H → LSTM H = features."""
    return _build_rnn(ctx, _PolicyLSTMModule, state_keys=tuple(ctx.state_keys))


def _build_gru(ctx: _BuildContext, kwargs: dict[str, Any]) -> _Backbone:
    """obs → FC H → FC H → GRU H = features."""
    return _build_rnn(ctx, _PolicyGRUModule, state_key=ctx.state_keys[0])


def _with_fourth_layer(
    ctx: _BuildContext, core_class: type, core_name: str, kwargs: dict[str, Any]
) -> _Backbone:
    """obs → FC H → FC H → ``core_class`` (output under ``(*hidden_key, core_name)``) →
    FC H = features."""
    fc = ctx.front()
    core_key = (*ctx.hidden_key, core_name)
    core = core_class(
        ctx.hidden,
        in_key=ctx.fc2_key,
        out_key=core_key,
        state_key=ctx.state_keys[0],
        is_init_key=ctx.is_init_key,
        **kwargs,
    )
    fourth = ctx.fourth(core, core_key)
    return _Backbone((fc, core, fourth), (core,), (ctx.fc2_key, core_key))


def _build_dnc(ctx: _BuildContext, kwargs: dict[str, Any]) -> _Backbone:
    """obs → FC H → FC H → DNC → FC H = features; ``"dnc_reg"`` adds the L2 group."""
    regularize = ctx.arch == "dnc_reg"
    l2_lambda = float(kwargs.get("l2_lambda", L2_LAMBDA)) if regularize else 0.0
    if l2_lambda < 0:
        raise ValueError(f"l2_lambda must be >= 0, got {l2_lambda!r}")
    dnc_kwargs = {k: v for k, v in kwargs.items() if k != "l2_lambda"}
    body = _with_fourth_layer(ctx, _PolicyDNCModule, "dnc", {"hidden_size": ctx.hidden, **dnc_kwargs})
    if not regularize:
        return body
    _, core, fourth = body.modules
    # The parameters that use or update the memory and the LSTM (paper §VII-B).
    regularized = (core.controller, core.interface_layer, fourth)
    return body._replace(regularized=regularized, l2_lambda=l2_lambda)


def _core_with_fourth_layer(core_class: type) -> Callable[[_BuildContext, dict], _Backbone]:
    """The builder of obs → FC H → FC H → ``core_class`` → FC H = features."""

    def build(ctx: _BuildContext, kwargs: dict[str, Any]) -> _Backbone:
        return _with_fourth_layer(ctx, core_class, ctx.arch, kwargs)

    return build


_DNC_KWARGS = frozenset({"memory_size", "word_size", "num_reads", "detach_memory"})

_ARCHS: dict[str, _Arch] = {
    "ff": _Arch(_build_ff),
    "lstm": _Arch(_build_lstm, root_state=LSTM_KEYS),
    "dnc": _Arch(_build_dnc, _DNC_KWARGS, state_prefix="dnc"),
    "dnc_reg": _Arch(_build_dnc, _DNC_KWARGS | {"l2_lambda"}, state_prefix="dnc"),
    "gru": _Arch(_build_gru, root_state=GRU_KEYS),
    "transformer": _Arch(
        _core_with_fourth_layer(_PolicyTransformerModule),
        frozenset({"context", "num_layers", "num_heads", "gated"}),
        state_prefix="transformer",
    ),
    "lru": _Arch(
        _core_with_fourth_layer(_PolicyLRUModule),
        frozenset({"state_size", "r_min", "r_max", "max_phase"}),
        state_prefix="lru",
    ),
}
"""The arch registry: name → builder, extra kwargs and state keys. A new memory is a core
module (on the protocol of :mod:`~memnav_rl.modules._recurrent_core`), its policy
subclass behind :class:`_PrimerOwnedByPolicy`, and one entry here."""

ARCHS: tuple[str, ...] = tuple(_ARCHS)
"""The accepted ``arch`` names: the paper's four in its order, then those beyond the paper."""


def make_policy(
    arch: str,
    obs_dim: int = 145,
    num_actions: int = 4,
    hidden: int = 128,
    *,
    return_log_prob: bool = False,
    observation_key: NestedKey = "observation",
    features_key: NestedKey = FEATURES_KEY,
    logits_key: NestedKey = LOGITS_KEY,
    action_key: NestedKey = "action",
    log_prob_key: NestedKey | None = None,
    hidden_key: NestedKey = "hidden",
    state_key: NestedKey | None = None,
    is_init_key: NestedKey = IS_INIT_KEY,
    action: str = "discrete",
    action_low: Any = None,
    action_high: Any = None,
    loc_key: NestedKey = LOC_KEY,
    scale_key: NestedKey = SCALE_KEY,
    continuous_head: str = "gaussian",
    components: int | None = None,
    anchors: Any = None,
    **memory_kwargs: Any,
) -> MemoryPolicy:
    """Build one of the paper's policies as a TorchRL actor.

    Args:
        arch: ``"ff"``, ``"lstm"``, ``"dnc"``, ``"dnc_reg"`` (the paper's) or ``"gru"``,
            ``"transformer"``, ``"lru"`` (beyond the paper; module doc).
        obs_dim: width of ``"observation"`` (144 lidar beams + goal heading).
        num_actions: number of discrete actions (``action="discrete"``) or the action's
            dimension A (``action="continuous"``: 2 for the SE(2) robot's ``(v, ω)``).
        hidden: width H of every layer (features are ``[*B, H]``).

    Keyword Args:
        return_log_prob: also write the log-probability of the chosen action, ``[*B]``,
            under ``log_prob_key`` (default ``False``). PPO, A2C and the other losses that
            weight by the behaviour policy (``ClipPPOLoss``'s ``"action_log_prob"``) need it.
        observation_key: the input, ``[*B, obs_dim]`` (default ``"observation"``).
        features_key: the last upstream layer Ψ, ``[*B, H]`` (default ``"features"``).
        logits_key: the readout, ``[*B, num_actions]`` (default ``"logits"``); with
            ``continuous_head="mixture"`` or ``"anchored"``, the component logits ``[*B, K]``.
        action_key: the action, ``[*B]`` int64 (default ``"action"``).
        log_prob_key: where ``return_log_prob`` writes (default ``"<action_key>_log_prob"``,
            ``"action_log_prob"``: the key TorchRL's PPO losses read by default).
        hidden_key: prefix of the intermediate layers' outputs (default ``"hidden"``:
            ``("hidden", "fc2")`` and, for the DNC, ``("hidden", "dnc")``), listed in
            ``policy.intermediate_keys``; ``WindowStateCollector`` leaves them out.
        state_key: prefix of the recurrent state. Default: the LSTM's state at the root
            (``"recurrent_state_h"``, ``"recurrent_state_c"``, ``LSTMModule``'s own keys),
            the GRU's at ``"recurrent_state"`` (``GRUModule``'s), the DNC's under ``"dnc"``,
            the transformer's under ``"transformer"``, the LRU's under ``"lru"``; a key
            ``p`` puts any of them under ``(*p, name)``.
            Two recurrent policies in one model need different ones.
        is_init_key: the episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        action: the action head, one of :data:`ACTION_HEADS`: ``"discrete"`` (default,
            logits and a categorical action ``[*B]`` int64) or ``"continuous"`` (``"loc"``,
            ``"scale"`` and an action ``[*B, A]`` float32 inside
            ``[action_low, action_high]``; module doc).
        action_low, action_high: the continuous action's box, a float or ``A`` floats
            each (default ``-1``, ``1``); e.g. ``(0, -w_max)``, ``(v_max, w_max)`` for
            ``SE2NavEnv``'s spec. Refused with ``action="discrete"``.
        loc_key, scale_key: where the continuous head writes (``"loc"``, ``"scale"``).
        continuous_head: with ``action="continuous"``, one of :data:`CONTINUOUS_HEADS`:
            ``"gaussian"`` (default: ``"loc"``, ``"scale"`` ``[*B, A]``), ``"mixture"``
            (``logits_key`` ``[*B, K]``, ``"loc"``, ``"scale"`` ``[*B, K, A]``; module doc)
            or ``"anchored"`` (the same keys, one component per anchor).
        components: the mixture's ``K`` (default
            :data:`~memnav_rl.modules.mixture.MIXTURE_COMPONENTS`, 5); only with
            ``continuous_head="mixture"``.
        anchors: ``continuous_head="anchored"`` only (and required there): ``K``
            actions of ``A`` floats each, inside the box, one component's anchor each
            (e.g. ``SE2NavEnv(...).primitives.tolist()``); each mean stays within the
            :func:`~memnav_rl.modules.mixture.residual_bounds` of its anchor.
        **memory_kwargs: for the DNC archs: ``memory_size`` (N, 128), ``word_size``
            (W, 32), ``num_reads`` (R, 2), ``detach_memory`` (True) and, for ``"dnc_reg"``,
            ``l2_lambda`` (0.1). For ``"transformer"``: ``context`` (K, 32), ``num_layers``
            (2), ``num_heads`` (4), ``gated`` (True, GTrXL gating). For ``"lru"``:
            ``state_size`` (S, 128), ``r_min`` (0.5), ``r_max`` (0.999), ``max_phase`` (2π).

    Returns:
        A :class:`MemoryPolicy`; ``make_policy(**policy.config)`` rebuilds it (the config
        lists the keyword arguments that differ from their defaults).

    Raises:
        ValueError: for an unknown ``arch``, a non-positive size, memory kwargs that the
            arch does not take, or two keys that coincide (or lie one under the other).
        TypeError: for a key that is not a NestedKey.

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = make_policy("ff")
        >>> td = policy(TensorDict({"observation": torch.randn(5, 145)}, [5]))
        >>> td["features"].shape, td["logits"].shape, td["action"].dtype
        (torch.Size([5, 128]), torch.Size([5, 4]), torch.int64)
        >>> make_policy(**policy.config).arch
        'ff'
        >>> ppo_actor = make_policy("lstm", return_log_prob=True, observation_key="obs")
        >>> ppo_actor.in_keys[0], ppo_actor.log_prob_keys
        ('obs', ['action_log_prob'])
        >>> mdn = make_policy("ff", num_actions=2, action="continuous", continuous_head="mixture",
        ...                   components=3, action_low=[0.0, -1.0], action_high=[1.0, 1.0])
        >>> out = mdn(TensorDict({"observation": torch.randn(5, 145)}, [5]))
        >>> out["logits"].shape, out["loc"].shape, out["action"].shape
        (torch.Size([5, 3]), torch.Size([5, 3, 2]), torch.Size([5, 2]))
    """
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    if action not in ACTION_HEADS:
        raise ValueError(f"action must be one of {ACTION_HEADS}, got {action!r}")
    if action == "discrete" and (action_low is not None or action_high is not None):
        raise ValueError(
            f"action_low/action_high are for action='continuous'; got action_low={action_low!r}, "
            f"action_high={action_high!r} with action='discrete'"
        )
    if continuous_head not in CONTINUOUS_HEADS:
        raise ValueError(
            f"continuous_head must be one of {CONTINUOUS_HEADS}, got {continuous_head!r}"
        )
    mixture = action == "continuous" and continuous_head == "mixture"
    if continuous_head != "gaussian" and action != "continuous":
        raise ValueError(
            f"continuous_head={continuous_head!r} is for action='continuous', got action={action!r}"
        )
    if components is not None and not mixture:
        raise ValueError(
            f"components is the mixture's K, for continuous_head='mixture'; got "
            f"components={components!r} with action={action!r}, continuous_head={continuous_head!r}"
        )
    anchored = action == "continuous" and continuous_head == "anchored"
    if not anchored and anchors is not None:
        raise ValueError(
            f"anchors are for continuous_head='anchored'; got anchors={anchors!r} with "
            f"action={action!r}, continuous_head={continuous_head!r}"
        )
    if anchored and anchors is None:
        raise ValueError(
            "continuous_head='anchored' needs anchors: K actions of num_actions floats each "
            "(e.g. an SE2NavEnv's primitives.tolist())"
        )
    if mixture:
        components = _positive_int(
            "components", MIXTURE_COMPONENTS if components is None else components
        )
    obs_dim = _positive_int("obs_dim", obs_dim)
    num_actions = _positive_int("num_actions", num_actions)
    hidden = _positive_int("hidden", hidden)
    if not isinstance(return_log_prob, bool):
        raise TypeError(f"return_log_prob must be a bool, got {return_log_prob!r}")
    keys = {
        "observation_key": observation_key,
        "features_key": features_key,
        "logits_key": logits_key,
        "loc_key": loc_key,
        "scale_key": scale_key,
        "action_key": action_key,
        "log_prob_key": log_prob_key,
        "hidden_key": hidden_key,
        "state_key": state_key,
        "is_init_key": is_init_key,
    }
    for name, key in keys.items():
        if key is not None or _KEY_DEFAULTS[name] is not None:
            keys[name] = _check_key(name, key)
    spec = _ARCHS[arch]
    allowed = spec.kwargs
    unknown = set(memory_kwargs) - allowed
    if unknown:
        raise ValueError(
            f"arch {arch!r} does not take {sorted(unknown)}; accepted extra kwargs: "
            f"{sorted(allowed) or 'none'}"
        )
    config: dict[str, Any] = {
        "arch": arch,
        "obs_dim": obs_dim,
        "num_actions": num_actions,
        "hidden": hidden,
    }
    if return_log_prob:
        config["return_log_prob"] = True
    box = None
    if action == "continuous":
        box = _action_box(num_actions, action_low, action_high)
        config.update(action=action, action_low=box[0].tolist(), action_high=box[1].tolist())
        if mixture:
            config.update(continuous_head=continuous_head, components=components)
        if anchored:
            try:
                anchor_rows = torch.as_tensor(anchors, dtype=torch.float32)
            except (TypeError, ValueError, RuntimeError) as err:
                raise ValueError(
                    f"anchors must be K actions of {num_actions} floats each, got {anchors!r}"
                ) from err
            head_module = AnchoredMixtureHead(hidden, anchor_rows, *box)
            config.update(continuous_head=continuous_head, anchors=anchor_rows.tolist())
    config.update({k: v for k, v in keys.items() if v != _KEY_DEFAULTS[k]})
    config.update(memory_kwargs)

    obs_k, feat_k, logits_k = keys["observation_key"], keys["features_key"], keys["logits_key"]
    hid = _key_tuple(keys["hidden_key"])
    prefix = None if keys["state_key"] is None else _key_tuple(keys["state_key"])
    state_entries = spec.state_keys(prefix)
    log_prob_k = keys["log_prob_key"]
    if log_prob_k is None and return_log_prob:
        act = _key_tuple(keys["action_key"])
        log_prob_k = _check_key("log_prob_key", (*act[:-1], f"{act[-1]}_log_prob"))
    head_keys = (
        {"loc_key": keys["loc_key"], "scale_key": keys["scale_key"]}
        if action == "continuous"
        else {}
    )
    if action == "discrete" or mixture or anchored:  # a mixture's logits: its components
        head_keys["logits_key"] = logits_k
    _check_distinct_keys(
        {
            "observation_key": obs_k,
            "features_key": feat_k,
            **head_keys,
            "action_key": keys["action_key"],
            "log_prob_key": log_prob_k if return_log_prob else None,
            "hidden_key": keys["hidden_key"],
            "is_init_key": keys["is_init_key"],
            **{f"state key {i}": k for i, k in enumerate(state_entries)},
        }
    )
    actor_kwargs = {
        "num_actions": num_actions,
        "logits_key": logits_k,
        "action_key": keys["action_key"],
        "return_log_prob": return_log_prob,
        "log_prob_key": log_prob_k,
        "action": action,
        "action_box": box,
        "loc_key": keys["loc_key"],
        "scale_key": keys["scale_key"],
        "continuous_head": continuous_head if action == "continuous" else None,
    }

    first = _ObservationLayer(obs_dim, hidden, obs_k)
    if mixture or anchored:
        readout = TensorDictModule(
            head_module if anchored else MixtureHead(hidden, components, *box),
            [feat_k],
            [logits_k, keys["loc_key"], keys["scale_key"]],
        )
    elif action == "continuous":
        readout = TensorDictModule(
            _ContinuousHead(hidden, *box), [feat_k], [keys["loc_key"], keys["scale_key"]]
        )
    else:
        readout = TensorDictModule(nn.Linear(hidden, num_actions), [feat_k], [logits_k])

    context = _BuildContext(
        arch, obs_dim, hidden, first, obs_k, feat_k, hid, state_entries, keys["is_init_key"]
    )
    body = spec.build(context, memory_kwargs)
    return MemoryPolicy(
        TensorDictSequential(*body.modules, readout),
        arch=arch,
        config=config,
        recurrent_modules=body.recurrent,
        regularized=body.regularized,
        l2_lambda=body.l2_lambda,
        intermediate_keys=body.intermediate,
        **actor_kwargs,
    )


def _check_distinct_keys(keys: dict[str, NestedKey | None]) -> None:
    """Raise ``ValueError`` if two of ``keys`` coincide or one lies under the other."""
    items = [(name, _key_tuple(k)) for name, k in keys.items() if k is not None]
    for i, (name_a, a) in enumerate(items):
        for name_b, b in items[i + 1 :]:
            n = min(len(a), len(b))
            if a[:n] == b[:n]:
                raise ValueError(
                    f"{name_a}={a if len(a) > 1 else a[0]!r} and "
                    f"{name_b}={b if len(b) > 1 else b[0]!r} collide (the same entry, or one "
                    "under the other): every key of a policy must be its own"
                )
