"""The window-state collector: collected data that keeps only each window's first state.

:class:`WindowStateCollector` is TorchRL's ``Collector`` storing, in place of the recurrent
state of every step, the state of each env at the window's first step, packed as
:mod:`memnav_rl.modules.window_state` lays it out (:func:`~memnav_rl.modules.window_state_layout`;
training unpacks it with :func:`~memnav_rl.modules.unpack_window_state`). The outputs of a
:class:`~memnav_rl.modules.MemoryPolicy`'s inner layers (its ``intermediate_keys``, under
``hidden_key``), which training recomputes too, are left out of the windows as well.

Where the env does not carry the state (no primer on it), :class:`WindowStateCollector`
holds the state itself between steps: the env and TorchRL's step bookkeeping then see no
recurrent state at all (no partial-reset merge of the link and the memory, no copy of
``"next"`` to the root), nor the inner layers' outputs. The collected batches are those of
an env with the primer, bit for bit.

To keep every step's state (for analysis), use TorchRL's ``Collector`` as usual; the
trainer's flag is ``AsyncDAgger(..., keep_full_state=True)``.
"""
from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.collectors import Collector

from memnav_rl.modules._recurrent_core import IS_INIT_KEY, _key_tuple
from memnav_rl.modules.dnc import DNCModule
from memnav_rl.modules.policies import _module_state_keys
from memnav_rl.modules.window_state import WINDOW_STATE_KEY, _state_numel, window_state_layout

__all__ = ["WindowStateCollector"]


def _state_flags(policy: nn.Module) -> dict[tuple[str, ...], tuple[NestedKey, bool]]:
    """Each recurrent state key of ``policy`` → (the episode-start flag its module reads,
    whether the module reads the state of a starting row as zero itself: a
    :class:`~memnav_rl.modules.DNCModule`)."""
    flags: dict[tuple[str, ...], tuple[NestedKey, bool]] = {}
    for module in policy.modules():
        flag = getattr(module, "is_init_key", IS_INIT_KEY)
        for key in _module_state_keys(module):
            flags.setdefault(_key_tuple(key), (flag, isinstance(module, DNCModule)))
    return flags


def _env_keys(env) -> set:
    """The keys the env writes at reset and step (observations and state)."""
    keys: set = set()
    for name in ("full_observation_spec", "full_state_spec"):
        spec = getattr(env, name, None)
        if spec is not None:
            keys.update(_key_tuple(k) for k in spec.keys(True, True))
    return keys


def _whole_nodes(tensordict: TensorDictBase, keys: Sequence[tuple[str, ...]]) -> list:
    """``keys`` to remove from ``tensordict``, a nested tensordict that holds nothing else
    named by its own key (so that no empty node is left behind)."""
    below: dict[tuple[str, ...], set[str]] = {}
    for key in keys:
        below.setdefault(key[:-1], set()).add(key[-1])
    out = []
    for prefix, leaves in below.items():
        node = tensordict.get(prefix, None) if prefix else None
        if node is not None and set(node.keys()) == leaves:
            out.append(prefix)
        else:
            out.extend((*prefix, leaf) for leaf in sorted(leaves))
    return out


def _intermediate_keys(policy) -> list[tuple[str, ...]]:
    """The inner-layer outputs (``MemoryPolicy.intermediate_keys``) of the policy or of the
    policies it wraps (the trainer's :class:`~memnav_rl.trainers.ExpertMixing`; none for
    another policy): training recomputes them, so a window leaves them out."""
    modules = policy.modules() if isinstance(policy, nn.Module) else [policy]
    keys = (_key_tuple(k) for m in modules for k in getattr(m, "intermediate_keys", ()))
    return list(dict.fromkeys(keys))


class _HeldState:
    """The policy call of a :class:`WindowStateCollector` that holds the recurrent state.

    Before each call the held state is put in the tensordict at the policy's state keys;
    after it, the policy's ``("next", *key)`` updates become the held state, and both are
    taken out again, so the env never sees them. A row whose episode starts holds the
    previous episode's state: it is zeroed (at ``zero_at[i]``, the entry's ``is_init``
    flag), as a primer's reset leaves it, but for the entries given ``None``: a
    :class:`~memnav_rl.modules.DNCModule` reads the state of such a row as zero itself,
    so its N × N link and memory are not copied at every episode start.

    A nested tensordict that holds nothing but such entries (the DNC's ``"dnc"``) moves
    as one piece: the policy's ``("next", "dnc")`` becomes the next call's ``"dnc"``.
    The policy's ``intermediate`` outputs (its inner layers', which training recomputes)
    are taken out after each call too: the env's steps do not carry them along.
    """

    def __init__(
        self,
        policy,
        keys: Sequence[tuple[str, ...]],
        zero_at: Sequence[NestedKey | None],
        state: Sequence[torch.Tensor],
        intermediate: Sequence[tuple[str, ...]] = (),
    ) -> None:
        self.policy = policy
        self.keys = list(keys)
        self.zero_at = list(zero_at)
        self.intermediate = list(intermediate)
        self._dropped: list[tuple[str, ...]] = []  # what goes after each call (set at 1st)
        self._single = list(range(len(self.keys)))  # entries moved one by one
        self._nodes: list[tuple[tuple[str, ...], list[int]]] | None = None  # set at 1st call
        self._values: dict[int, torch.Tensor] = dict(enumerate(state))
        self._held_nodes: dict[tuple[str, ...], TensorDictBase] = {}

    @property
    def state(self) -> list[torch.Tensor]:
        """The held state, one tensor ``[*B, *shape]`` per key."""
        values = dict(self._values)
        for prefix, members in self._nodes or []:
            node = self._held_nodes[prefix]
            values.update({i: node.get(self.keys[i][len(prefix) :]) for i in members})
        return [values[i] for i in range(len(self.keys))]

    def _plan(self, out: TensorDictBase) -> None:
        """Find the nested tensordicts that hold state entries only (once)."""
        groups: dict[tuple[str, ...], list[int]] = {}
        for i, key in enumerate(self.keys):
            groups.setdefault(key[:-1], []).append(i)
        self._dropped = _whole_nodes(out, self.intermediate)
        self._nodes, single = [], []
        for prefix, members in groups.items():
            node = out.get(("next", *prefix), None) if prefix else None
            leaves = {self.keys[i][-1] for i in members}
            if (
                node is not None
                and all(self.zero_at[i] is None for i in members)
                and set(node.keys()) == leaves
                and set(out.get(prefix).keys()) == leaves
            ):
                self._nodes.append((prefix, members))
            else:
                single.extend(members)
        self._single = single

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        for prefix, node in self._held_nodes.items():
            tensordict.set(prefix, node)
        for i in self._single:
            value, flag = self._values[i], self.zero_at[i]
            start = None if flag is None else tensordict.get(flag, None)
            if start is not None and bool(start.any()):
                dims = tensordict.batch_dims
                shape = (*start.shape[:dims], *([1] * (value.dim() - dims)))
                value = torch.where(start.reshape(shape), 0, value)
            tensordict.set(self.keys[i], value)
        out = self.policy(tensordict)
        if self._nodes is None:
            self._plan(out)
            self._values = {i: self._values[i] for i in self._single}
        for prefix, _ in self._nodes:
            self._held_nodes[prefix] = out.pop(("next", *prefix))
            out.del_(prefix)
        for i in self._single:
            key = self.keys[i]
            self._values[i] = out.pop(("next", *key))
            out.del_(key)
        for key in self._dropped:
            out.pop(key, None)
        for prefix in {self.keys[i][:-1] for i in self._single if len(self.keys[i]) > 1}:
            for depth in range(len(prefix), 0, -1):  # the nested tensordicts left empty
                for root in ((), ("next",)):
                    node = out.get((*root, *prefix[:depth]), None)
                    if node is not None and not len(node.keys()):
                        out.del_((*root, *prefix[:depth]))
        node = out.get("next", None)
        if node is not None and not len(node.keys()):
            # "next" held the state update only: the env's step gets no "next" (TorchRL
            # would merge an empty one into every step's output)
            out.del_("next")
        if out is not tensordict:
            for key in self.keys:
                tensordict.pop(key, None)
        return out

    def __getattr__(self, name: str):
        if name == "policy":  # not set yet (e.g. while unpickling)
            raise AttributeError(name)
        return getattr(self.policy, name)


class WindowStateCollector(Collector):
    """TorchRL's ``Collector`` storing the recurrent state at each window's start only.

    Takes ``Collector``'s arguments; a batch is a ``[*B, T]`` window (``T`` =
    ``frames_per_batch / B`` steps of every env). The policy's recurrent state entries
    (:func:`~memnav_rl.modules.recurrent_state_keys`; the root ones and their ``"next"``
    updates) are left out of the batch and replaced by the state every env had at the
    window's first step, packed under :data:`WINDOW_STATE_KEY` (module doc). Everything
    else is ``Collector``'s. For a policy without state it is ``Collector``.

    With several workers: ``MultiAsyncCollector(..., collector_class=WindowStateCollector)``.
    ``split_trajs=True`` is refused (a batch must be whole windows).

    The env need not carry the state: without the policy's primer on it, the collector
    holds the state itself between steps (module doc), which saves TorchRL's per-step work
    on every state entry (for the DNC, the partial-reset merge and the ``"next"`` → root
    copy of the N × N link and the memory). ``auto_register_policy_transforms`` then adds
    only a missing ``InitTracker``, never the primer. An env with the primer carries the
    state as with ``Collector``; the batches are the same either way.

    Footprint per frame at the defaults (B = 16, T = 5, float32), measured with
    ``benchmarks/dagger_throughput.py --footprint``: see ``docs/torchrl_gymnasium.md``.
    """

    def __init__(self, *args, **kwargs) -> None:
        if kwargs.get("split_trajs"):
            raise ValueError(
                "WindowStateCollector needs whole [B, T] windows: split_trajs=True is not "
                "supported (use torchrl's Collector to split trajectories)"
            )
        self._held: _HeldState | None = None
        self._held_flags: dict[tuple[str, ...], tuple[NestedKey, bool]] = {}
        super().__init__(*args, **kwargs)
        policy = getattr(self, "_wrapped_policy_uncompiled", None) or self.policy
        layout = window_state_layout(policy) if isinstance(policy, nn.Module) else []
        carrier = self._carrier
        batch = carrier.batch_size
        if self._held_flags:
            # the env does not carry the state: this collector holds it, zeros at first
            self._window_keys = [e.key for e in layout]
            values = self._held_zeros(layout, policy, batch)
            zero_at = [
                None if self._held_flags[k][1] else self._held_flags[k][0]
                for k in self._window_keys
            ]
            self._held = _HeldState(
                policy, self._window_keys, zero_at, values, _intermediate_keys(policy)
            )
            self._wrapped_policy = self._held
        else:
            self._window_keys = [e.key for e in layout if e.key in carrier.keys(True, True)]
            values = [carrier.get(k) for k in self._window_keys]
        if not self._window_keys:
            return
        dtypes = {v.dtype for v in values}
        if len(dtypes) != 1:
            raise TypeError(
                f"the recurrent state entries have dtypes {sorted(map(str, dtypes))}; "
                "WindowStateCollector packs one dtype (cast the policy with .to(dtype))"
            )
        steps = int(self.frames_per_batch)
        numel = _state_numel([v.shape[len(batch) :] for v in values])
        width = -(-numel // steps)
        self._window_steps = steps
        self._packed = torch.zeros(*batch, steps * width, dtype=values[0].dtype)
        drop = [*self._window_keys, *[("next", *k) for k in self._window_keys]]
        rollout = getattr(self, "_final_rollout", None)
        drop += _whole_nodes(carrier if rollout is None else rollout, _intermediate_keys(policy))
        if rollout is not None:
            names = rollout.names
            rollout = rollout.exclude(*drop)
            rollout.set(
                (WINDOW_STATE_KEY, "packed"),
                torch.zeros(*rollout.batch_size, width, dtype=values[0].dtype),
            )
            rollout.set(
                (WINDOW_STATE_KEY, "step"),
                torch.arange(steps, dtype=torch.int16).expand(rollout.batch_size).clone(),
            )
            rollout.names = names
            self._final_rollout = rollout
        self._drop = drop

    def _maybe_setup_policy_env_transforms(self, env, policy):
        """Collector's, but for an env that does not carry the policy's state: then this
        collector holds it (:class:`_HeldState`, set up in ``__init__``) and only a missing
        ``InitTracker`` is appended (with ``auto_register_policy_transforms=True``), never
        the primer."""
        if not isinstance(policy, nn.Module):
            return super()._maybe_setup_policy_env_transforms(env, policy)
        flags = _state_flags(policy)
        carried = _env_keys(env)
        if not flags or set(flags) <= carried:
            return super()._maybe_setup_policy_env_transforms(env, policy)
        if set(flags) & carried:
            raise ValueError(
                "the env carries part of the policy's recurrent state "
                f"({sorted(map(str, set(flags) & carried))} but not "
                f"{sorted(map(str, set(flags) - carried))}): append the policy's whole primer "
                "(env.append_transform(policy.make_tensordict_primer())), or none"
            )
        self._held_flags = flags
        if self._auto_register_policy_transforms is True:
            from torchrl.envs import InitTracker

            for flag in dict.fromkeys(f for f, _ in flags.values()):
                if isinstance(flag, str) and (flag,) not in carried:
                    env = env.append_transform(InitTracker(init_key=flag))
                    carried = _env_keys(env)
        return env

    @staticmethod
    def _held_zeros(layout, policy: nn.Module, batch: torch.Size) -> list[torch.Tensor]:
        first = next(iter(policy.parameters()), None)
        kwargs = {} if first is None else {"dtype": first.dtype, "device": first.device}
        return [torch.zeros(*batch, *e.shape, **kwargs) for e in layout]

    def rollout(self) -> TensorDictBase | None:
        """One window: ``Collector.rollout`` plus the packed state of its first step."""
        if not self._window_keys:
            return super().rollout()
        carrier = self._carrier
        batch = carrier.batch_size
        offset = 0
        held = None if self._held is None else self._held.state
        rows = self._packed.view(-1, self._packed.shape[-1])
        starting: dict = {}  # per episode-start flag: the rows it sets (found once)
        for i, key in enumerate(self._window_keys):
            source = carrier.get(key) if held is None else held[i]
            flat = source.reshape(*batch, -1)
            width = flat.shape[-1]
            self._packed[..., offset : offset + width].copy_(flat)
            if held is not None:
                # a row starting an episode holds the last episode's state: zero, as a
                # primer's reset leaves it (only those rows are written)
                flag = self._held_flags[key][0]
                if flag not in starting:
                    start = carrier.get(flag, None)
                    starting[flag] = (
                        start.reshape(-1).nonzero().squeeze(-1)
                        if start is not None and bool(start.any())
                        else None
                    )
                if starting[flag] is not None:
                    rows.narrow(-1, offset, width).index_fill_(0, starting[flag], 0)
            offset += width
        result = super().rollout()
        if result is None:
            return None
        steps = self._window_steps
        packed = self._packed.view(*batch, steps, -1)
        if result.get((WINDOW_STATE_KEY, "packed"), None) is not None:
            result.get((WINDOW_STATE_KEY, "packed")).copy_(packed)
        else:
            result = result.exclude(*self._drop)
            result.set((WINDOW_STATE_KEY, "packed"), packed.clone())
            result.set(
                (WINDOW_STATE_KEY, "step"),
                torch.arange(steps, dtype=torch.int16).expand(result.batch_size).clone(),
            )
        return result
