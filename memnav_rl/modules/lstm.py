"""The LSTM core: torchrl's ``LSTMModule`` with the conventions of the other memnav_rl cores.

:class:`LSTMCore` is ``torchrl.modules.LSTMModule`` (one ``nn.LSTM`` layer, state h and c
``[*B, 1, H]`` under ``"recurrent_state_h"`` and ``"recurrent_state_c"``, LSTMModule's own
default keys) that also

- checks the shape of an incoming state and raises ``ValueError`` naming the key (instead
  of failing inside ``nn.LSTM``);
- refuses a state without the episode-start flag (``KeyError`` naming ``InitTracker``, as
  :class:`~memnav_rl.modules.DNCModule` does), and starts a bare call (neither) from zero;
- reads the flag from ``is_init_key`` (``LSTMModule`` itself only knows ``"is_init"``);
- gives a primer in the dtype and device of its parameters (torchrl's is float32);
- follows the protocol of every memory core (:mod:`memnav_rl.modules._recurrent_core`).

It is the core of the paper's ``"lstm"`` policy (§IV). Sequential and recurrent mode are
``LSTMModule``'s: in recurrent mode it reads the state stored at each episode start inside
the window (the zero the primer put there) and at the window's first step.
"""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.modules import LSTMModule

from memnav_rl.modules._recurrent_core import (
    IS_INIT_KEY,
    _TorchRLCore,
    forward_with_is_init,
)
from memnav_rl.modules.memory import _positive_int

LSTM_KEYS: tuple[str, ...] = ("recurrent_state_h", "recurrent_state_c")
"""State keys of the ``"lstm"`` policy (``LSTMModule``'s defaults), each ``[*B, 1, H]``."""


class LSTMCore(_TorchRLCore, LSTMModule):
    """One LSTM layer as a TorchRL recurrent module, with checked state and a renamable flag.

    Args:
        input_size: width of x_t.
        hidden_size: H, width of h_t (the output).

    Keyword Args:
        in_key: x_t ``[*B, input_size]`` (``[*B, T, input_size]`` in recurrent mode).
        out_key: h_t ``[*B, H]``.
        state_keys: where h_{t−1} and c_{t−1}, each ``[*B, 1, H]``, are read (default
            :data:`LSTM_KEYS`); h_t and c_t are written to ``("next", *key)``.
        is_init_key: episode-start flag ``[*B, 1]`` bool (default ``"is_init"``).
        default_recurrent_mode: the mode outside ``set_recurrent_mode`` (default sequential).

    >>> import torch
    >>> from tensordict import TensorDict
    >>> lstm = LSTMCore(6, 4, in_key="x", out_key="y")
    >>> td = lstm(TensorDict({"x": torch.randn(3, 6), "is_init": torch.ones(3, 1, dtype=torch.bool)}, [3]))
    >>> td["y"].shape, td["next", "recurrent_state_c"].shape
    (torch.Size([3, 4]), torch.Size([3, 1, 4]))
    """

    _rnn_name = "lstm"

    def __init__(
        self,
        input_size: int,
        hidden_size: int,
        *,
        in_key: NestedKey = "lstm_input",
        out_key: NestedKey = "lstm_output",
        state_keys: tuple[NestedKey, NestedKey] = LSTM_KEYS,
        is_init_key: NestedKey = IS_INIT_KEY,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        input_size = _positive_int("input_size", input_size)
        hidden_size = _positive_int("hidden_size", hidden_size)
        if not isinstance(state_keys, (tuple, list)) or len(state_keys) != 2:
            raise ValueError(f"state_keys must be two keys (h, c), got {state_keys!r}")
        super().__init__(
            input_size=input_size,
            hidden_size=hidden_size,
            **self._torchrl_keys(in_key, out_key, tuple(state_keys)),
            default_recurrent_mode=default_recurrent_mode,
        )
        self._set_protocol(is_init_key, 2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """``LSTMModule.forward`` with the checks of the module doc."""
        hidden = self.lstm.hidden_size
        present = []
        for key in self.in_keys[1:3]:
            value = tensordict.get(key, None)
            expected = (*tensordict.batch_size, 1, hidden)
            if value is not None:
                present.append(key)
                if tuple(value.shape) != expected:
                    raise ValueError(
                        f"LSTM state {key!r} has shape {tuple(value.shape)}, expected {expected}"
                    )
        return forward_with_is_init(
            super().forward, tensordict, self.is_init_key, bool(present), "the LSTM policy",
            present[0] if present else None,
        )
