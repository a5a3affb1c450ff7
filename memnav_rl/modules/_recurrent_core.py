"""The recurrent-core protocol every memory follows, and the frame of the cores that scan.

Every memory core of a policy (the LSTM, the GRU, the DNC, the transformer, the LRU) is a
:class:`_CoreProtocol`: it reads x_t from ``in_key``, its state from :attr:`state_keys`
and the episode-start flag from ``is_init_key``, writes y_t (``output_size`` wide) to
``out_key`` and the updated state to ``("next", *key)`` for each state key, gives
``state_shapes()`` (the per-sample shape of each state tensor, by name), a zero
:meth:`initial_state` and a primer in the dtype and device of its parameters, and says
whether it reads only the state stored at a window's first step
(:attr:`reads_window_start`). The policy (:func:`~memnav_rl.modules.make_policy`), the
state-key check (:func:`~memnav_rl.modules.recurrent_state_keys`) and the window-state
packing read a core through this protocol only.

:class:`_RecurrentCore` is the frame of a core that keeps its state under one prefix
``state_key`` in the tensordict: the key set-up and checks, the recurrent mode, the reading
of the incoming state and the writing of the new one. A subclass gives
``state_shapes()`` and ``_scan(x, is_init, state)``, the computation over
``T`` steps, and is a small file (:mod:`~memnav_rl.modules.lru`,
:mod:`~memnav_rl.modules.transformer`); the DNC keeps its own ``forward`` (its compiled and
fused paths) on the same frame. The LSTM and GRU cores are torchrl's modules with the
protocol added (:mod:`~memnav_rl.modules.lstm`, :mod:`~memnav_rl.modules.gru`).

One call runs one step (sequential mode) or the whole last batch dim of a ``[*B, T]``
tensordict under ``torchrl.modules.set_recurrent_mode(True)``, starting from the state
stored at the first step of each row (the states stored at later steps are not read).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import TensorDictPrimer
from torchrl.modules import recurrent_mode as _torchrl_recurrent_mode

from memnav_rl.modules.memory import _positive_int

IS_INIT_KEY = "is_init"
"""Default key of the episode-start flag ``[*B, 1]`` bool that the recurrent modules read."""


def _key_tuple(key: NestedKey) -> tuple[str, ...]:
    """``"a"`` → ``("a",)``; a tuple stays as it is."""
    return (key,) if isinstance(key, str) else tuple(key)


def _check_key(name: str, key: object) -> NestedKey:
    """A valid NestedKey (a non-empty str, or a non-empty tuple of them), else ``TypeError``."""
    ok = (isinstance(key, str) and key) or (
        isinstance(key, tuple) and key and all(isinstance(k, str) and k for k in key)
    )
    if not ok:
        raise TypeError(
            f"{name} must be a non-empty str or a tuple of non-empty str (a NestedKey), "
            f"got {key!r}"
        )
    return key[0] if isinstance(key, tuple) and len(key) == 1 else key


def missing_is_init_error(module: str, is_init_key: NestedKey, state_key: NestedKey) -> KeyError:
    """The error a recurrent module raises when it has a state but no episode-start flag."""
    return KeyError(
        f"{module} found its recurrent state {state_key!r} but no {is_init_key!r} entry, so it "
        "cannot tell where episodes start (the state would leak across episodes and the "
        "logits recomputed in training would differ from the collected ones). Add "
        "torchrl.envs.InitTracker() to the env (env.append_transform(InitTracker())), or use "
        f"memnav_rl.envs.GridNavEnv, which writes {is_init_key!r}."
    )


def forward_with_is_init(
    forward, tensordict: TensorDictBase, is_init_key: NestedKey, has_state: bool, module: str,
    state_key: NestedKey,
) -> TensorDictBase:
    """Run a torchrl recurrent module's ``forward``, which reads ``"is_init"`` only, with the
    flag taken from ``is_init_key``.

    A missing flag with a state present raises :func:`missing_is_init_error`; with neither,
    the call starts from the zero state (all flags False). ``"is_init"`` is left as it was.
    """
    flags = tensordict.get(is_init_key, None)
    if flags is None:
        if has_state:
            raise missing_is_init_error(module, is_init_key, state_key)
        flags = torch.zeros((*tensordict.batch_size, 1), dtype=torch.bool, device=tensordict.device)
    had_alias = IS_INIT_KEY in tensordict.keys()
    if had_alias and is_init_key == IS_INIT_KEY:
        return forward(tensordict)
    saved = tensordict.get(IS_INIT_KEY) if had_alias else None
    out = forward(tensordict.set(IS_INIT_KEY, flags))
    if had_alias:
        return out.set(IS_INIT_KEY, saved)
    return out.exclude(IS_INIT_KEY, inplace=True)


class _CoreProtocol:
    """What every memory core gives (module doc); mixed into each core's class.

    A core sets ``in_key``, ``out_key``, ``is_init_key``, ``output_size``, ``state_names``
    (the names of its state tensors) and ``_state_entries`` (name → the key it is read
    from), and defines ``state_shapes()``, the per-sample shape of each state tensor,
    ``{name: shape}`` in ``state_names`` order. The rest follows from those here.
    """

    reads_window_start: bool = True
    """Whether the core reads only the state stored at a window's first step and resets
    on its flag itself (the DNC, transformer and LRU), rather than the state stored at
    every episode start inside the window (torchrl's LSTM and GRU, which read the zero
    the primer left there)."""

    _primer_class: type[TensorDictPrimer] = TensorDictPrimer
    """The primer :meth:`make_tensordict_primer` builds (the DNC's writes fewer zeros)."""

    @property
    def state_keys(self) -> list[tuple[str, ...]]:
        """The keys the state is read from, one per name of ``state_names``, in that order."""
        return [_key_tuple(self._state_entries[name]) for name in self.state_names]

    def _like(self) -> torch.Tensor:
        """A parameter whose dtype and device the state takes."""
        return next(self.parameters())

    def initial_state(self, batch: int, like: torch.Tensor) -> dict[str, torch.Tensor]:
        """Zero state for ``batch`` samples, ``{name: [batch, *shape]}``, dtype of ``like``."""
        return {
            k: torch.zeros(batch, *shape, dtype=like.dtype, device=like.device)
            for k, shape in self.state_shapes().items()
        }

    def make_tensordict_primer(self) -> TensorDictPrimer:
        """A ``TensorDictPrimer`` adding the zero state under the state keys at reset.

        Dtype and device follow the module's parameters (torchrl's own LSTM and GRU
        primers are always float32).
        """
        like = self._like()
        specs = Composite()
        for name, shape in self.state_shapes().items():
            specs[self._state_entries[name]] = Unbounded(
                shape=shape, dtype=like.dtype, device=like.device
            )
        return self._primer_class(specs, expand_specs=True)


class _TorchRLCore(_CoreProtocol):
    """The protocol on torchrl's ``LSTMModule`` and ``GRUModule`` (mixed in before them).

    Their keys are torchrl's lists: x_t is ``in_keys[0]``, the state entries follow it,
    then the episode-start flag; y_t is ``out_keys[0]``. The subclass names its torch
    module (``_rnn_name``, ``"lstm"`` or ``"gru"``) and calls :meth:`_set_protocol` at the
    end of its ``__init__``.
    """

    reads_window_start = False  # torchrl's modules read the state stored at every episode start
    _rnn_name: str

    @staticmethod
    def _torchrl_keys(
        in_key: NestedKey, out_key: NestedKey, state_keys: tuple[NestedKey, ...]
    ) -> dict[str, list]:
        """torchrl's ``in_keys``, ``out_keys`` for x_t, y_t and the state keys (checked)."""
        state = [_check_key(f"state key {i}", k) for i, k in enumerate(state_keys)]
        return {
            "in_keys": [_check_key("in_key", in_key), *state, IS_INIT_KEY],
            "out_keys": [_check_key("out_key", out_key), *(("next", *_key_tuple(k)) for k in state)],
        }

    def _set_protocol(self, is_init_key: NestedKey, num_states: int) -> None:
        """Read the flag from ``is_init_key`` and name the state entries after their keys'
        last parts (``"recurrent_state_h"``, ...)."""
        self.is_init_key = _check_key("is_init_key", is_init_key)
        if self.is_init_key != IS_INIT_KEY:
            self.in_keys = [*self.in_keys[: 1 + num_states], self.is_init_key]
        self.output_size = self._rnn.hidden_size
        keys = self.in_keys[1 : 1 + num_states]
        self.state_names = tuple(_key_tuple(k)[-1] for k in keys)
        if len(set(self.state_names)) < num_states:
            raise ValueError(
                f"the state keys {keys!r} must end in different names (they name the state "
                "tensors)"
            )
        self._state_entries = dict(zip(self.state_names, keys))

    @property
    def _rnn(self) -> torch.nn.Module:
        return getattr(self, self._rnn_name)

    @property
    def in_key(self) -> NestedKey:
        """Where x_t is read from."""
        return self.in_keys[0]

    @property
    def out_key(self) -> NestedKey:
        """Where h_t is written."""
        return self.out_keys[0]

    def state_shapes(self) -> dict[str, tuple[int, ...]]:
        """``{name: (1, H)}`` for each state entry (one layer's h, or h and c)."""
        shape = (self._rnn.num_layers, self._rnn.hidden_size)
        return {name: shape for name in self.state_names}

    def _like(self) -> torch.Tensor:
        return self._rnn.weight_hh_l0


class _RecurrentCore(_CoreProtocol, TensorDictModuleBase):
    """Base of a recurrent core that keeps its state under ``state_key`` in the tensordict.

    Subclasses set ``state_names`` (through the ``state_names`` argument), define
    :meth:`state_shapes` (per-sample shape of each state tensor, fixed once the core is
    built) and ``_scan``::

        _scan(x [N, T, input_size], is_init [N, T] bool, state {name: [N, *shape]})
            -> (y [N, T, output_size], {name: [N, T, *shape]})

    where ``is_init[:, t]`` means "step t starts an episode: forget everything before it".
    A core with its own ``forward`` (the DNC) builds it from :meth:`_inputs`,
    :meth:`_read_state` and :meth:`_write_next`.
    """

    _display_name: str | None = None
    """The module's name in the missing-flag error (default: its class name)."""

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
        self._next_prefix = ("next", *prefix)
        clash = {_key_tuple(k) for k in (self.in_key, self.out_key, self.is_init_key)}
        if len(clash) < 3 or any(k[: len(prefix)] == prefix for k in clash):
            raise ValueError(
                f"in_key={self.in_key!r}, out_key={self.out_key!r}, is_init_key="
                f"{self.is_init_key!r} and the state prefix state_key={self.state_key!r} must "
                "all differ (and none may lie under the state prefix)"
            )
        self.in_keys = [self.in_key, self.is_init_key, *self._state_entries.values()]
        self.out_keys = [self.out_key, *self._next_entries.values()]
        self._shapes: dict[str, tuple[int, ...]] | None = None

    @property
    def recurrent_mode(self) -> bool:
        """Whether a call runs over the time dim (torchrl's ``set_recurrent_mode`` decides)."""
        mode = _torchrl_recurrent_mode()
        return bool(self._default_recurrent_mode) if mode is None else bool(mode)

    def _fixed_shapes(self) -> dict[str, tuple[int, ...]]:
        """:meth:`state_shapes`, computed once (the sizes are fixed when the core is built;
        a forward reads them several times)."""
        if self._shapes is None:
            self._shapes = self.state_shapes()
        return self._shapes

    def _inputs(
        self, tensordict: TensorDictBase
    ) -> tuple[torch.Size, torch.Tensor, torch.Tensor, bool]:
        """The checked inputs of a call: ``(batch_shape, x [N, T, input_size], is_init [N, T]
        bool, recurrent)``, T = 1 in sequential mode and the last batch dim in recurrent mode.

        Refuses a state without the episode-start flag (:func:`missing_is_init_error`); with
        neither, every flag is False.
        """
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
                name = self._display_name or type(self).__name__
                raise missing_is_init_error(name, self.is_init_key, present[0])
        recurrent = self.recurrent_mode
        if recurrent:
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
        return batch_shape, x, init, recurrent

    def _read_state(
        self, tensordict: TensorDictBase, batch_shape: torch.Size, x: torch.Tensor,
        recurrent: bool,
    ) -> dict[str, torch.Tensor]:
        """The incoming state as ``{name: [N, *shape]}`` (the first step's, in recurrent mode).

        A missing entry reads as zeros; an entry of the wrong shape raises ``ValueError``.
        """
        batch = x.shape[0]
        state = {}
        zeros = None
        # one lookup of the state's node, then one per entry in it
        node = tensordict.get(self.state_key, None)
        if node is not None and not is_tensor_collection(node):
            raise ValueError(
                f"{self.state_key!r} must hold the state entries {self.state_names}, got a "
                f"{type(node).__name__}"
            )
        for name, shape in self._fixed_shapes().items():
            key = self._state_entries[name]
            value = None if node is None else node.get(name, None)
            if value is None:
                zeros = self.initial_state(batch, x) if zeros is None else zeros
                state[name] = zeros[name]
                continue
            if tuple(value.shape) != (*batch_shape, *shape):
                raise ValueError(
                    f"state {key!r} has shape {tuple(value.shape)}, expected "
                    f"{(*batch_shape, *shape)} (batch dims {tuple(batch_shape)} then {shape})"
                )
            if recurrent:
                value = value.reshape(batch, batch_shape[-1], *shape)[:, 0]
            state[name] = value.reshape(batch, *shape)
        return state

    def _write_next(
        self, tensordict: TensorDictBase, batch_shape: torch.Size, values: dict
    ) -> None:
        """Set the new state (``values``, each ``[N, ...]`` or ``[N, T, ...]`` flat over the
        batch dims) at the ``("next", *state_key, name)`` entries.

        As one new nested tensordict where there is none yet (one write instead of one per
        entry); entry by entry into an existing one, so that its other entries stay.
        """
        shapes = self._fixed_shapes()
        reshaped = {
            name: values[name].reshape(*batch_shape, *shapes[name]) for name in self.state_names
        }
        if tensordict.get(self._next_prefix, None) is None:
            node = TensorDict(reshaped, batch_size=batch_shape, device=tensordict.device)
            tensordict.set(self._next_prefix, node)
            return
        for name, value in reshaped.items():
            tensordict.set(self._next_entries[name], value)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run one step (sequential mode) or every step of the last batch dim (recurrent)."""
        batch_shape, x, init, recurrent = self._inputs(tensordict)
        state = self._read_state(tensordict, batch_shape, x, recurrent)
        y, new = self._scan(x, init, state)
        if not recurrent:  # the one step, without its time dim
            y = y[:, 0]
            new = {name: value[:, 0] for name, value in new.items()}
        tensordict.set(self.out_key, y.reshape(*batch_shape, self.output_size))
        self._write_next(tensordict, batch_shape, new)
        return tensordict
