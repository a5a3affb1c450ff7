"""A chain of TensorDict modules run without their per-module wrappers (private).

A policy built by :func:`~memnav_rl.modules.make_policy` is a TorchRL actor over a
``TensorDictSequential`` of ``TensorDictModule`` layers and one memory core. A call of it
goes, per layer, through tensordict's wrappers (the dispatch of keyword inputs, the
``skip_existing`` mode, the in/out key plumbing, a ``TensorDict.from_any`` per output,
which looks for pandas on the import path at every call in tensordict 0.14), and, per
sequential level, through an update of the tensordict with itself. On a batch of 16
environments that bookkeeping costs more than the layers' arithmetic.

:func:`direct_chain` flattens such a chain once into its leaf modules; :func:`run_chain`
runs them on a tensordict as the wrappers would, with the same values written under
the same keys: a plain ``TensorDictModule`` (no ``method``, no keyword inputs, writing in
place) gets its input tensors read and its output tensors set directly, and any other
module (a memory core) is called as usual. Whatever the direct call does not cover is
left to the wrappers themselves, per module and per call: a module or sequence with hooks,
an input that is missing or not a tensor, an output that is not a tensor or a tuple of
them, ``skip_existing`` mode, and ``torch.compile`` tracing (:func:`run_chain` then
returns ``None`` and the caller runs the chain as usual).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.nn.utils import skip_existing
from torch import nn
from torch.nn.modules import module as _nn_module


def _has_hooks(module: nn.Module) -> bool:
    """Whether ``module`` has its own forward hooks (a direct call would skip them)."""
    return bool(module._forward_hooks or module._forward_pre_hooks)


def _global_hooks() -> bool:
    """Whether any global ``nn.Module`` forward hook is registered."""
    return bool(_nn_module._global_forward_hooks or _nn_module._global_forward_pre_hooks)


def _plain_sequence(module: nn.Module) -> bool:
    """A ``TensorDictSequential`` whose call is its modules' calls in order, each on what
    the one before returned (no ``tensordict_out``, no selection of its outputs)."""
    return (
        type(module) is TensorDictSequential
        and not module.partial_tolerant
        and not module._select_before_return
        and module.inplace is None
    )


def _plain_module(module: nn.Module) -> bool:
    """A ``TensorDictModule`` whose call is ``module.module(*inputs)`` written in place."""
    return (
        type(module) is TensorDictModule
        and module.method is None
        and not module.method_kwargs
        and module._kwargs is None
        and not module._get_kwargs
        and module.inplace is True
    )


def direct_chain(sequence: TensorDictSequential) -> tuple[list[nn.Module], list[nn.Module]]:
    """``(leaves, sequences)``: the modules ``sequence`` runs, in order, nested plain
    sequences flattened, and every plain sequence met on the way (``sequence`` first).

    A nested sequence that is not plain (partial, selecting its outputs, ...) stays one
    leaf, called as usual.
    """
    leaves: list[nn.Module] = []
    sequences: list[nn.Module] = []

    def walk(seq: TensorDictSequential) -> None:
        sequences.append(seq)
        for module in seq._module_iter():
            if _plain_sequence(module):
                walk(module)
            else:
                leaves.append(module)

    walk(sequence)
    return leaves, sequences


def _call_direct(module: TensorDictModule, tensordict: TensorDictBase) -> bool:
    """Run a plain ``TensorDictModule`` on ``tensordict`` without its wrappers; ``False``
    (nothing run) where its inputs are not all present tensors."""
    inputs = []
    for key in module.in_keys:
        value = tensordict.get(key, None)
        if not isinstance(value, torch.Tensor):
            return False
        inputs.append(value)
    outputs = module.module(*inputs)
    out_keys = module.out_keys_source
    if isinstance(outputs, torch.Tensor):
        outputs = (outputs,)
    if (
        type(outputs) is tuple
        and len(outputs) == len(out_keys)
        and all(isinstance(t, torch.Tensor) for t in outputs)
    ):
        for key, value in zip(out_keys, outputs):
            if key != "_":
                tensordict.set(key, value)
        return True
    # any other output (a dict, a tensordict, ...): TensorDictModule's own handling of it
    if isinstance(outputs, (dict, TensorDictBase)) and all(k in outputs for k in module.out_keys):
        outputs = tuple(outputs.get(k) for k in module.out_keys)
    if not isinstance(outputs, tuple):
        outputs = (outputs,)
    module._write_to_tensordict(tensordict, outputs, tensordict)
    return True


def run_chain(
    leaves: Sequence[nn.Module], sequences: Sequence[nn.Module], tensordict: TensorDictBase
) -> TensorDictBase | None:
    """Run the chain of :func:`direct_chain` on ``tensordict``; returns what the chain's
    sequence would: ``tensordict``, written in place (or what the last module that returns
    a tensordict of its own returned, as ``TensorDictSequential`` hands each module's
    result to the next).

    ``None`` (nothing run) where the direct call does not apply to the chain as a whole:
    hooks on a sequence or global ones, ``skip_existing`` mode, ``torch.compile`` tracing.
    """
    if torch.compiler.is_compiling() or skip_existing() or _global_hooks():
        return None
    if any(_has_hooks(s) for s in sequences):
        return None
    for module in leaves:
        if _plain_module(module) and not _has_hooks(module):
            if _call_direct(module, tensordict):
                continue
        tensordict = module(tensordict)
    return tensordict
