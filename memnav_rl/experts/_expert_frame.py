"""The frame of the expert transforms and of the policies that drive by their labels (private).

:class:`~memnav_rl.experts.expert.AStarExpert` (grid) and
:class:`~memnav_rl.experts.se2_expert.SE2Expert` (SE(2)) are stateful TorchRL transforms
of the same shape: appended to a map-set env, they read a few keys of every reset and
step output and write the expert's label. What they share lives here: the keys, the
check of the base env they are appended to, the batch check on reset, the ``"_reset"``
and ``"_step"`` masks handed to the labelling, and the refusal to be called on a lone
tensordict (the label depends on the episode's history, which only the env's calls give).
"""

from __future__ import annotations

from typing import ClassVar

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs.transforms import Transform


class _ExpertTransform(Transform):
    """An expert appended to an env: labels every reset and step output.

    A subclass sets the class attributes and defines ``_label_reset(data, n, mask)``
    (``mask``: the ``"_reset"`` entry ``[B, 1]`` or ``None`` for all ``n`` envs) and
    ``_label_step(data, stepping)`` (``stepping``: the ``"_step"`` entry or ``None``), each
    writing the labels into ``data`` and returning it.

    Class attributes:
        _IN_KEYS: the keys read from the env's output.
        _OUT_KEYS: the keys written.
        _ENV_ATTRS: what the expert takes from the base env (never its grid).
        _ENV_NAME: the env it belongs to, with its article (``"a GridNavEnv"``).
    """

    _IN_KEYS: ClassVar[tuple[str, ...]] = ()
    _OUT_KEYS: ClassVar[tuple[str, ...]] = ()
    _ENV_ATTRS: ClassVar[tuple[str, ...]] = ()
    _ENV_NAME: ClassVar[str] = ""

    def __init__(self) -> None:
        super().__init__(in_keys=list(self._IN_KEYS), out_keys=list(self._OUT_KEYS))

    def _base_env(self):
        """The env under the transforms, checked to offer ``_ENV_ATTRS``."""
        name = type(self).__name__
        parent = self.parent
        if parent is None:
            raise RuntimeError(f"{name} must be appended to an env (TransformedEnv)")
        base = parent.base_env
        for attr in self._ENV_ATTRS:
            if not hasattr(base, attr):
                raise TypeError(
                    f"{name} needs {self._ENV_NAME}-like base env with '{attr}', got "
                    f"{type(base).__name__}"
                )
        return base

    def _check_inputs(self, data: TensorDictBase) -> None:
        missing = [k for k in self._IN_KEYS if k not in data.keys()]
        if missing:
            raise KeyError(
                f"{type(self).__name__} needs {list(self._IN_KEYS)} in the env's output, "
                f"missing {missing}"
            )

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        if tensordict_reset.batch_dims != 1:
            raise ValueError(
                f"{type(self).__name__} needs a batched env with batch_size [B], got "
                f"{list(tensordict_reset.batch_size)}"
            )
        n = int(tensordict_reset.batch_size[0])
        mask = None if tensordict is None else tensordict.get("_reset", None)
        return self._label_reset(tensordict_reset, n, mask)

    def _step(
        self, tensordict: TensorDictBase, next_tensordict: TensorDictBase
    ) -> TensorDictBase:
        return self._label_step(next_tensordict, tensordict.get("_step", None))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Not available: the expert is stateful; append it to an env instead."""
        name = type(self).__name__
        raise RuntimeError(
            f"{name} labels from the history of an episode; append it to {self._ENV_NAME} "
            f"with TransformedEnv(env, {name}()) instead of calling it on a tensordict"
        )


class _CopyLabel(nn.Module):
    """The expert's label as the action (a copy: the policy's output is its own tensor)."""

    def forward(self, label: torch.Tensor) -> torch.Tensor:
        return label.clone()
