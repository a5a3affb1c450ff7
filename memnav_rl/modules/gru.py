"""The GRU core: torchrl's ``GRUModule`` with the conventions of the other memnav_rl cores.

:class:`GRUCore` is ``torchrl.modules.GRUModule`` (one ``nn.GRU`` layer, state
``[*B, 1, H]`` under ``"recurrent_state"``, GRUModule's own default key) that also

- checks the shape of an incoming state and raises ``ValueError`` naming the key (instead
  of failing inside ``nn.GRU``);
- refuses a state without the episode-start flag (``KeyError`` naming ``InitTracker``, as
  :class:`~memnav_rl.modules.DNCModule` does), and starts a bare call (neither) from zero;
- reads the flag from ``is_init_key`` (``GRUModule`` itself only knows ``"is_init"``);
- gives a primer in the dtype and device of its parameters (torchrl's is float32);
- follows the protocol of every memory core (:mod:`memnav_rl.modules._recurrent_core`):
  ``state_keys``, ``state_shapes()``, ``initial_state``, ``output_size``.

Sequential and recurrent mode are ``GRUModule``'s: in recurrent mode it reads the state
stored at each episode start inside the window (the zero the primer put there) and at the
window's first step.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.modules import GRUModule

from memnav_rl.modules._recurrent_core import (
    IS_INIT_KEY,
    _check_key,
    _TorchRLCore,
    forward_with_is_init,
)
from memnav_rl.modules.memory import _positive_int

GRU_KEYS: tuple[str, ...] = ("recurrent_state",)
"""State key of the GRU core (``GRUModule``'s default), ``[*B, 1, H]``."""


class GRUCore(_TorchRLCore, GRUModule):
    """One GRU layer as a TorchRL recurrent module, with checked state and a renamable flag.

    Args:
        input_size: width of x_t.
        hidden_size: H, width of h_t (the output).

    Keyword Args:
        in_key: x_t ``[*B, input_size]`` (``[*B, T, input_size]`` in recurrent mode).
        out_key: h_t ``[*B, H]``.
        state_key: where h_{t−1} ``[*B, 1, H]`` is read (default ``"recurrent_state"``);
            h_t is written to ``("next", *state_key)``.
        is_init_key: episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        default_recurrent_mode: the mode outside ``set_recurrent_mode`` (default sequential).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> gru = GRUCore(6, 4, in_key="x", out_key="y")
    >>> td = gru(TensorDict({"x": torch.randn(3, 6), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    >>> td["y"].shape, td["next", "recurrent_state"].shape
    (torch.Size([3, 4]), torch.Size([3, 1, 4]))
    """

    _rnn_name = "gru"

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        *,
        in_key: NestedKey = "gru_input",
        out_key: NestedKey = "gru_output",
        state_key: NestedKey = GRU_KEYS[0],
        is_init_key: NestedKey = IS_INIT_KEY,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        input_size = _positive_int("input_size", input_size)
        hidden_size = _positive_int("hidden_size", hidden_size)
        state_key = _check_key("state_key", state_key)
        super().__init__(
            input_size=input_size,
            hidden_size=hidden_size,
            **self._torchrl_keys(in_key, out_key, (state_key,)),
            default_recurrent_mode=default_recurrent_mode,
        )
        self._set_protocol(is_init_key, 1)

    @property
    def state_key(self) -> NestedKey:
        """Where h_{t−1} is read from."""
        return self.in_keys[1]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``GRUModule.forward`` with the checks of the class doc."""
        key = self.state_key
        value = tensordict.get(key, None)
        if value is not None:
            expected = (*tensordict.batch_size, self.gru.num_layers, self.gru.hidden_size)
            if tuple(value.shape) != expected:
                raise ValueError(
                    f"GRU state {key!r} has shape {tuple(value.shape)}, expected {expected}"
                )
        return forward_with_is_init(
            super().forward, tensordict, self.is_init_key, value is not None, "the GRU core", key
        )
