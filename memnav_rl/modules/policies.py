"""The paper's four policies (§IV, §VII-B) as TorchRL actors: FF, LSTM, DNC, regularized DNC.

Every policy reads ``"observation"`` ``[*B, 145]`` (+ ``"is_init"`` and its recurrent state),
writes ``"features"`` ``[*B, 128]`` (the last upstream layer Ψ), ``"logits"`` ``[*B, 4]``
(the linear readout) and ``"action"`` ``[*B]`` int64, drawn from ``Categorical(logits)``
under TorchRL's ``RANDOM`` exploration type and the argmax under ``DETERMINISTIC``.

Architectures (hidden width H = 128, ReLU after every fully connected layer):

- ``"ff"``: obs → FC H → FC H → FC H = features → linear readout. No recurrent state.
- ``"lstm"``: obs → FC H → FC H → LSTM H (``torchrl.modules.LSTMModule``) = features → readout.
- ``"dnc"``: obs → FC H → FC H → :class:`~memnav_rl.modules.dnc.DNCModule` (LSTM H controller
  + N × W memory, R read heads, one write head) → FC H over ``[h_t, r_t]`` = features → readout.
- ``"dnc_reg"``: ``"dnc"`` with an L2 penalty λ = 0.1 on the parameters that use or update the
  memory and the LSTM: the controller LSTM, the interface layer and the fourth FC layer.
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Categorical as CategoricalSpec
from torchrl.data import Unbounded
from torchrl.envs.transforms import Compose, TensorDictPrimer
from torchrl.modules import LSTMModule, ProbabilisticActor

from memnav_rl.modules.dnc import DNCModule
from memnav_rl.modules.memory import _positive_int

ARCHS: tuple[str, ...] = ("ff", "lstm", "dnc", "dnc_reg")
"""The accepted ``arch`` names, in the paper's order."""

L2_LAMBDA = 0.1
"""λ of the regularized DNC's L2 penalty (paper §VII-B)."""

FEATURES_KEY = "features"
LOGITS_KEY = "logits"
LSTM_KEYS = ("recurrent_state_h", "recurrent_state_c")
"""State keys of the ``"lstm"`` policy (``LSTMModule``'s defaults), each ``[*B, 1, H]``."""


class _ObservationLayer(nn.Linear):
    """The first fully connected layer; checks the observation width before applying."""

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if observation.shape[-1] != self.in_features:
            raise ValueError(
                f"'observation' has last dim {observation.shape[-1]} (shape "
                f"{tuple(observation.shape)}), expected obs_dim={self.in_features}"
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


class _PolicyLSTMModule(_PrimerOwnedByPolicy, LSTMModule):
    """``LSTMModule`` whose primer is given by the enclosing :class:`MemoryPolicy`.

    It also checks the shape of an incoming state, ``[*B, 1, hidden]``, and raises
    ``ValueError`` naming the key instead of failing inside ``nn.LSTM``; a missing
    ``"is_init"`` reads as "no reset" (as in :class:`DNCModule`).
    """

    def forward(self, tensordict):
        hidden = self.lstm.hidden_size
        for key in self.in_keys[1:3]:
            value = tensordict.get(key, None)
            expected = (*tensordict.batch_size, 1, hidden)
            if value is not None and tuple(value.shape) != expected:
                raise ValueError(
                    f"LSTM state {key!r} has shape {tuple(value.shape)}, expected {expected}"
                )
        if "is_init" in tensordict.keys():
            return super().forward(tensordict)
        flags = torch.zeros((*tensordict.batch_size, 1), dtype=torch.bool, device=tensordict.device)
        out = super().forward(tensordict.set("is_init", flags))
        return out.exclude("is_init", inplace=True)


class _PolicyDNCModule(_PrimerOwnedByPolicy, DNCModule):
    """:class:`DNCModule` whose primer is given by the enclosing :class:`MemoryPolicy`."""


def _core_primer(module: nn.Module) -> TensorDictPrimer:
    """The primer of a recurrent core, with the dtype and device of its parameters.

    For the LSTM this is ``LSTMModule.make_tensordict_primer``'s (zeros ``[1, H]`` under
    each state key), built here because torchrl's always uses float32.
    """
    if isinstance(module, LSTMModule):
        weight = module.lstm.weight_hh_l0
        spec = {
            key: Unbounded(
                shape=(1, module.lstm.hidden_size), dtype=weight.dtype, device=weight.device
            )
            for key in module.in_keys[1:3]
        }
        return TensorDictPrimer(spec, expand_specs=True)
    return DNCModule.make_tensordict_primer(module)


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


class MemoryPolicy(ProbabilisticActor):
    """A categorical actor over a backbone that writes ``"features"`` and ``"logits"``.

    Built by :func:`make_policy`; ``config`` holds the keyword arguments that rebuild it
    (``make_policy(**policy.config)``), ``arch`` its architecture name, ``recurrent``
    whether it carries state. ``l2_lambda`` and :meth:`regularized_parameters` give the
    L2 group (empty, λ = 0 for every arch but ``"dnc_reg"``); :meth:`penalty` is
    ``l2_lambda · Σ_θ ‖θ‖²`` over that group.
    """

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
    ) -> None:
        super().__init__(
            backbone,
            in_keys=[LOGITS_KEY],
            out_keys=["action"],
            spec=CategoricalSpec(num_actions),
            distribution_class=torch.distributions.Categorical,
            return_log_prob=False,
        )
        self.arch = arch
        self.config = dict(config)
        self.l2_lambda = float(l2_lambda)
        self._recurrent_modules = recurrent_modules
        self._regularized_modules = regularized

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


def make_policy(
    arch: str,
    obs_dim: int = 145,
    num_actions: int = 4,
    hidden: int = 128,
    **memory_kwargs: Any,
) -> MemoryPolicy:
    """Build one of the paper's policies as a TorchRL actor.

    Args:
        arch: ``"ff"``, ``"lstm"``, ``"dnc"`` or ``"dnc_reg"``.
        obs_dim: width of ``"observation"`` (144 lidar beams + goal heading).
        num_actions: number of discrete actions.
        hidden: width H of every layer (features are ``[*B, H]``).
        **memory_kwargs: for the DNC archs only: ``memory_size`` (N, 128), ``word_size``
            (W, 32), ``num_reads`` (R, 2), ``detach_memory`` (True) and, for ``"dnc_reg"``,
            ``l2_lambda`` (0.1).

    Returns:
        A :class:`MemoryPolicy`; ``make_policy(**policy.config)`` rebuilds it.

    Raises:
        ValueError: for an unknown ``arch``, a non-positive size or memory kwargs that the
            arch does not take.

    Examples:
        >>> from tensordict import TensorDict
        >>> policy = make_policy("ff")
        >>> td = policy(TensorDict({"observation": torch.randn(5, 145)}, [5]))
        >>> td["features"].shape, td["logits"].shape, td["action"].dtype
        (torch.Size([5, 128]), torch.Size([5, 4]), torch.int64)
        >>> make_policy(**policy.config).arch
        'ff'
    """
    if arch not in ARCHS:
        raise ValueError(f"arch must be one of {ARCHS}, got {arch!r}")
    obs_dim = _positive_int("obs_dim", obs_dim)
    num_actions = _positive_int("num_actions", num_actions)
    hidden = _positive_int("hidden", hidden)
    dnc_keys = {"memory_size", "word_size", "num_reads", "detach_memory"}
    allowed = (
        set()
        if arch in ("ff", "lstm")
        else dnc_keys | ({"l2_lambda"} if arch == "dnc_reg" else set())
    )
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
        **memory_kwargs,
    }
    first = _ObservationLayer(obs_dim, hidden)
    readout = TensorDictModule(nn.Linear(hidden, num_actions), [FEATURES_KEY], [LOGITS_KEY])

    if arch == "ff":
        body = TensorDictModule(_mlp(obs_dim, hidden, 3, first), ["observation"], [FEATURES_KEY])
        return MemoryPolicy(
            TensorDictSequential(body, readout), arch=arch, config=config, num_actions=num_actions
        )

    fc = TensorDictModule(_mlp(obs_dim, hidden, 2, first), ["observation"], [("hidden", "fc2")])
    if arch == "lstm":
        lstm = _PolicyLSTMModule(
            input_size=hidden,
            hidden_size=hidden,
            in_keys=[("hidden", "fc2"), *LSTM_KEYS, "is_init"],
            out_keys=[FEATURES_KEY, *[("next", k) for k in LSTM_KEYS]],
        )
        return MemoryPolicy(
            TensorDictSequential(fc, lstm, readout),
            arch=arch,
            config=config,
            num_actions=num_actions,
            recurrent_modules=(lstm,),
        )

    l2_lambda = float(memory_kwargs.get("l2_lambda", L2_LAMBDA)) if arch == "dnc_reg" else 0.0
    if l2_lambda < 0:
        raise ValueError(f"l2_lambda must be >= 0, got {l2_lambda!r}")
    dnc_kwargs = {k: v for k, v in memory_kwargs.items() if k in dnc_keys}
    core = _PolicyDNCModule(
        hidden, hidden, in_key=("hidden", "fc2"), out_key=("hidden", "dnc"), **dnc_kwargs
    )
    fourth = TensorDictModule(
        nn.Sequential(nn.Linear(core.output_size, hidden), nn.ReLU()),
        [("hidden", "dnc")],
        [FEATURES_KEY],
    )
    backbone = TensorDictSequential(fc, core, fourth, readout)
    # The parameters that use or update the memory and the LSTM (paper §VII-B).
    regularized = (core.controller, core.interface_layer, fourth) if arch == "dnc_reg" else ()
    return MemoryPolicy(
        backbone,
        arch=arch,
        config=config,
        num_actions=num_actions,
        recurrent_modules=(core,),
        regularized=regularized,
        l2_lambda=l2_lambda,
    )
