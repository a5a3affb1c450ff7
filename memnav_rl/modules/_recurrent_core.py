"""The shared frame of the transformer and LRU cores: keys, state in the tensordict, modes.

:class:`_RecurrentCore` does for a recurrent core what :class:`~memnav_rl.modules.DNCModule`
does for the DNC: it reads x_t from ``in_key``, its state from ``(*state_key, name)`` and
the episode-start flag from ``is_init_key``, writes y_t to ``out_key`` and the updated state
to ``("next", *state_key, name)``, gives a primer, and runs one step per call (sequential
mode) or the whole last batch dim of a ``[*B, T]`` tensordict under
``torchrl.modules.set_recurrent_mode(True)``, starting from the state stored at the first
step of each row (the states stored at later steps are not read). A subclass gives
:meth:`state_shapes` and ``_scan(x, is_init, state)``, the computation over ``T`` steps.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules import recurrent_mode as _torchrl_recurrent_mode

from memnav_rl.modules.dnc import IS_INIT_KEY, _check_key, _key_tuple, missing_is_init_error
from memnav_rl.modules.memory import _positive_int


class _RecurrentCore(TensorDictModuleBase):
    """Base of a recurrent core that keeps its state under ``state_key`` in the tensordict.

    Subclasses set ``state_names`` (before calling ``__init__``'s key set-up, via the
    ``state_names`` argument), define :meth:`state_shapes` (per-sample shape of each state
    tensor) and ``_scan``::

        _scan(x [N, T, input_size], is_init [N, T] bool, state {name: [N, *shape]})
            -> (y [N, T, output_size], {name: [N, T, *shape]})

    where ``is_init[:, t]`` means "step t starts an episode: forget everything before it".
    """

    def __init__(
        self,
        input_size: int,
        output_size: int,
        state_names: tuple[str, ...],
        *,
        in_key: NestedKey,
        out_key: NestedKey,
        state_key: NestedKey,
        is_init_key: NestedKey = IS_INIT_KEY,
        default_recurrent_mode: bool | None = None,
    ) -> None:
        super().__init__()
        self.input_size = _positive_int("input_size", input_size)
        self.output_size = _positive_int("output_size", output_size)
        self.state_names = tuple(state_names)
        self._default_recurrent_mode = default_recurrent_mode
        self.in_key = _check_key("in_key", in_key)
        self.out_key = _check_key("out_key", out_key)
        self.state_key = _check_key("state_key", state_key)
        self.is_init_key = _check_key("is_init_key", is_init_key)
        prefix = _key_tuple(self.state_key)
        self._state_entries = {name: (*prefix, name) for name in self.state_names}
        self._next_entries = {name: ("next", *prefix, name) for name in self.state_names}
        clash = {_key_tuple(k) for k in (self.in_key, self.out_key, self.is_init_key)}
        if len(clash) < 3 or any(k[: len(prefix)] == prefix for k in clash):
            raise ValueError(
                f"in_key={self.in_key!r}, out_key={self.out_key!r}, is_init_key="
                f"{self.is_init_key!r} and the state prefix state_key={self.state_key!r} must "
                "all differ (and none may lie under the state prefix)"
            )
        self.in_keys = [self.in_key, self.is_init_key, *self._state_entries.values()]
        self.out_keys = [self.out_key, *self._next_entries.values()]

    @property
    def state_keys(self) -> list[tuple[str, ...]]:
        """The keys the state is read from, ``(*state_key, name)``, in ``state_names`` order."""
        return list(self._state_entries.values())

    @property
    def recurrent_mode(self) -> bool:
        """Whether a call runs over the time dim (torchrl's ``set_recurrent_mode`` decides)."""
        mode = _torchrl_recurrent_mode()
        return bool(self._default_recurrent_mode) if mode is None else bool(mode)

    def _like(self) -> torch.Tensor:
        """A parameter whose dtype and device the state takes."""
        return next(self.parameters())

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` adding the zero state under ``state_key`` at reset.

        Dtype and device follow the module's parameters.
        """
        like = self._like()
        specs = Composite()
        for name, shape in self.state_shapes().items():
            specs[self._state_entries[name]] = Unbounded(
                shape=shape, dtype=like.dtype, device=like.device
            )
        return TensorDictPrimer(specs, expand_specs=True)

    def initial_state(self, batch: int, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """Zero state for ``batch`` samples, ``{name: [batch, *shape]}``, dtype of ``like``."""
        return {
            k: torch.zeros(batch, *shape, dtype=like.dtype, device=like.device)
            for k, shape in self.state_shapes().items()
        }

    def _read_state(
        self, tensordict: TensorDictBase, batch_shape: torch.Size, x: torch.Tensor, batch: int
    ) -> dict[str, torch.Tensor]:
        """The incoming state as ``{name: [N, *shape]}`` (the first step's, in recurrent mode)."""
        state = {}
        zeros = None
        for name, shape in self.state_shapes().items():
            key = self._state_entries[name]
            value = tensordict.get(key, None)
            if value is None:
                zeros = self.initial_state(batch, x) if zeros is None else zeros
                state[name] = zeros[name]
                continue
            if tuple(value.shape) != (*batch_shape, *shape):
                raise ValueError(
                    f"state {key!r} has shape {tuple(value.shape)}, expected "
                    f"{(*batch_shape, *shape)} (batch dims {tuple(batch_shape)} then {shape})"
                )
            if self.recurrent_mode:
                value = value.reshape(batch, batch_shape[-1], *shape)[:, 0]
            state[name] = value.reshape(batch, *shape)
        return state

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run one step (sequential mode) or every step of the last batch dim (recurrent)."""
        x_full = tensordict.get(self.in_key)
        if x_full.shape[-1] != self.input_size:
            raise ValueError(
                f"{self.in_key!r} has last dim {x_full.shape[-1]}, expected input_size="
                f"{self.input_size}"
            )
        batch_shape = tensordict.batch_size
        is_init = tensordict.get(self.is_init_key, None)
        if is_init is None:
            present = [k for k in self._state_entries.values() if k in tensordict.keys(True)]
            if present:
                raise missing_is_init_error(type(self).__name__, self.is_init_key, present[0])
        if self.recurrent_mode:
            if len(batch_shape) == 0:
                raise ValueError(
                    "recurrent mode needs a time dim: got a tensordict with batch_size []"
                )
            steps = batch_shape[-1]
        else:
            steps = 1
        x = x_full.reshape(-1, steps, self.input_size)
        batch = x.shape[0]
        if is_init is None:
            init = torch.zeros(batch, steps, dtype=torch.bool, device=x.device)
        else:
            init = is_init.reshape(batch, steps).bool()
        state = self._read_state(tensordict, batch_shape, x, batch)
        y, new = self._scan(x, init, state)
        shapes = self.state_shapes()
        if self.recurrent_mode:
            tensordict.set(self.out_key, y.reshape(*batch_shape, self.output_size))
            for name in self.state_names:
                value = new[name].reshape(*batch_shape, *shapes[name])
                tensordict.set(self._next_entries[name], value)
        else:
            tensordict.set(self.out_key, y[:, 0].reshape(*batch_shape, self.output_size))
            for name in self.state_names:
                value = new[name][:, 0].reshape(*batch_shape, *shapes[name])
                tensordict.set(self._next_entries[name], value)
        return tensordict
