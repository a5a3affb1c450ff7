"""The packed window-start state: its layout and its unpacking for training.

A TorchRL collector stores every entry of every step, the recurrent state included, twice
(at the root and under ``"next"``). For the DNC that is the N × N link and the N × W memory
per step: 172 KiB per frame at the default sizes. Training reads none of it but the
state at the first step of each ``[B, T]`` window (the recurrent call restarts from
there, see :class:`~memnav_rl.modules.DNCModule`). The window-state collector
(``WindowStateCollector``, :mod:`memnav_rl.trainers.window_state`) stores just that: the
state of each env at the start of the window, flattened and split over the window's ``T``
steps, ``[*B, T, ceil(S / T)]`` under ``("window_state", "packed")`` for a state of ``S``
numbers per env, so a frame costs ``S / T`` numbers (17 KiB for the DNC at ``T = 5``).
:func:`window_state_layout` says which state entries are packed, in which order;
:func:`unpack_window_state` gives them back for training
(:class:`~memnav_rl.objectives.DAggerLoss` calls it itself).

``WindowStateCollector`` is still importable from here (and from
:mod:`memnav_rl.modules`), its home before it moved beside the trainers: the package's
face (``memnav_rl/__init__.py``) puts the name back here after both wings have loaded, so
this module, below the trainers, never imports from them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn

from memnav_rl.modules._recurrent_core import IS_INIT_KEY, _CoreProtocol, _key_tuple
from memnav_rl.modules.policies import _module_state_keys, recurrent_state_keys

__all__ = [
    "WINDOW_STATE_KEY",
    "StateEntry",
    "unpack_window_state",
    "window_state_layout",
]

WINDOW_STATE_KEY = "window_state"
"""Root entry of the packed window-start state: ``"packed"`` ``[*B, T, C]`` (the state)
and ``"step"`` ``[*B, T]`` int16 (each step's index in its window, checked on unpacking)."""


def _reads_window_start(module: nn.Module) -> bool:
    """Whether ``module`` is a core that reads only a window's first state and resets on
    its flag itself (the DNC, the transformer and the LRU)."""
    return isinstance(module, _CoreProtocol) and module.reads_window_start


class StateEntry(NamedTuple):
    """One recurrent state entry of a policy, as :func:`window_state_layout` lists it."""

    key: tuple[str, ...]
    """Where the state is read from (the update goes to ``("next", *key)``)."""
    shape: tuple[int, ...]
    """Its per-env shape (without the batch dims)."""
    reset: NestedKey | None
    """``None`` for a :class:`~memnav_rl.modules.DNCModule`, transformer or LRU entry (the
    module reads only the window's first step and resets on its flag itself); otherwise the module's
    episode-start flag, where the unpacked state is zero (``LSTMModule`` and ``GRUModule``
    read the state at every episode start inside a window, as the collector's primer
    left it: zero)."""


def _module_state_shapes(module: nn.Module) -> list[tuple[int, ...]]:
    """Per-env shape of each of ``module``'s state keys, in :func:`_module_state_keys` order."""
    if isinstance(module, _CoreProtocol):
        shapes = module.state_shapes()
        return [tuple(shapes[name]) for name in module.state_names]
    # torchrl's own LSTMModule and GRUModule
    rnn = getattr(module, "lstm", None) or getattr(module, "gru", None)
    return [(rnn.num_layers, rnn.hidden_size)] * len(_module_state_keys(module))


def window_state_layout(policy: nn.Module) -> list[StateEntry]:
    """The recurrent state entries of ``policy``, in the order they are packed.

    Raises ``ValueError`` if two modules share a state key
    (:func:`~memnav_rl.modules.recurrent_state_keys`).

    >>> from memnav_rl.modules import make_policy
    >>> [e.key for e in window_state_layout(make_policy("lstm"))]
    [('recurrent_state_h',), ('recurrent_state_c',)]
    """
    recurrent_state_keys(policy)
    layout: list[StateEntry] = []
    seen: set[tuple[str, ...]] = set()
    for module in policy.modules():
        keys = _module_state_keys(module)
        if not keys:
            continue
        reset = (
            None
            if _reads_window_start(module)
            else getattr(module, "is_init_key", IS_INIT_KEY)
        )
        for key, shape in zip(keys, _module_state_shapes(module)):
            key = _key_tuple(key)
            if key not in seen:
                seen.add(key)
                layout.append(StateEntry(key, shape, reset))
    return layout


def _state_numel(shapes: Sequence[torch.Size]) -> int:
    return sum(math.prod(s) for s in shapes)


def unpack_window_state(
    tensordict: TensorDictBase, policy: nn.Module | Sequence[StateEntry]
) -> TensorDictBase:
    """Put the window-start state packed by :class:`WindowStateCollector` back in place.

    Args:
        tensordict: a ``[*B, T]`` batch with :data:`WINDOW_STATE_KEY` (returned unchanged
            without it).
        policy: the policy whose state was packed, or its :func:`window_state_layout`
            (which keys, in which order; pass the layout to skip the module walk).

    Returns:
        A shallow copy of ``tensordict`` without :data:`WINDOW_STATE_KEY`, with each state
        key set, ``[*B, T, ...]``: for a :class:`~memnav_rl.modules.DNCModule`, the
        window-start state at every step (a stride-0 view: no memory; the module reads the
        first step only); for another recurrent module, the window-start state zeroed
        where its ``is_init`` flag is set (what the collector's primer stored there).
        In recurrent mode the logits, losses and gradients equal those computed from the
        full stored state.

    Raises:
        ValueError: if the batch is not made of whole windows (its ``"step"`` entries are
            not ``0, 1, ..., T − 1`` along the last batch dim), or if the packed width does
            not fit the policy's state.
    """
    window = tensordict.get(WINDOW_STATE_KEY, None)
    if window is None:
        return tensordict
    packed = window.get("packed")
    step = window.get("step")
    batch = tensordict.batch_size
    if len(batch) == 0:
        raise ValueError("a packed window state needs a [*B, T] batch, got batch_size []")
    steps = batch[-1]
    expected = torch.arange(steps, dtype=step.dtype, device=step.device)
    if not bool((step == expected).all()):
        raise ValueError(
            f"{WINDOW_STATE_KEY!r} holds the state of each window's first step, but this batch "
            f"is not made of whole windows: its 'step' entries along the last dim are "
            f"{step.reshape(-1, steps)[0].tolist()} (first row), expected 0..{steps - 1}. "
            "Unpack before slicing or reshaping the time dim."
        )
    layout = window_state_layout(policy) if isinstance(policy, nn.Module) else list(policy)
    first = packed.reshape(*batch[:-1], -1)
    out = tensordict.exclude(WINDOW_STATE_KEY)
    needed = _state_numel([e.shape for e in layout])
    offset = 0
    for key, shape, reset in layout:
        size = math.prod(shape)
        if offset + size > first.shape[-1]:
            raise ValueError(
                f"the packed window state has {first.shape[-1]} numbers per env, fewer than "
                f"the policy's state needs ({needed}): was it collected with another policy?"
            )
        start = first[..., offset : offset + size].reshape(*batch[:-1], 1, *shape)
        offset += size
        value = start.expand(*batch, *shape)
        if reset is not None:
            flags = tensordict.get(reset, None)
            if flags is not None:
                flags = flags.reshape(*batch, *([1] * len(shape)))
                value = torch.where(flags, torch.zeros((), dtype=value.dtype), value)
        out.set(key, value)
    if -(-offset // steps) != packed.shape[-1]:
        raise ValueError(
            f"the packed window state is {packed.shape[-1]} wide per step; the policy's state "
            f"({offset} numbers per env over {steps} steps) needs {-(-offset // steps)}: was "
            "it collected with another policy?"
        )
    return out

