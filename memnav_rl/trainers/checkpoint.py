"""Training checkpoints: model, optimizer, config and counters in one safe file.

A checkpoint is a plain dictionary saved with :func:`torch.save` and read back with
``torch.load(weights_only=True)``, so it holds only tensors, numbers, strings, lists and
dicts (no pickled classes)::

    {"format": "memnav_rl.checkpoint", "version": 1,
     "model": policy.state_dict(), "optimizer": optimizer.state_dict() or None,
     "config": {"model": {"arch": ..., <make_policy kwargs>}, ...},
     "counters": {"frames": int, "updates": int, ...}}

``config["model"]`` holds the keyword arguments of :func:`memnav_rl.modules.make_policy`,
so :func:`load_policy` can rebuild the network without the training script.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "load_checkpoint",
    "load_policy",
    "restore_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "memnav_rl.checkpoint"
CHECKPOINT_VERSION = 1
_REQUIRED = ("format", "version", "model", "optimizer", "config", "counters")


def _plain(value: Any, where: str) -> Any:
    """Convert ``value`` to builtins that ``torch.load(weights_only=True)`` accepts."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, Mapping):
        return {
            (k if isinstance(k, (str, int)) else str(k)): _plain(v, f"{where}.{k}")
            for k, v in value.items()
        }
    if isinstance(value, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return value.item()
    raise TypeError(
        f"{where} holds a {type(value).__name__} ({value!r}); a checkpoint accepts only "
        "None, bool, int, float, str, tensors, lists and dicts (convert configs with "
        "OmegaConf.to_container first)"
    )


def save_checkpoint(
    path: str | os.PathLike,
    policy: nn.Module,
    optimizer: torch.optim.Optimizer | None,
    config: Mapping[str, Any],
    counters: Mapping[str, int | float],
) -> Path:
    """Write a checkpoint atomically (temporary file, then rename) and return its path.

    Args:
        path: destination file; parent folders are created.
        policy: the network whose ``state_dict()`` is stored.
        optimizer: its optimizer (state continues on resume), or ``None``.
        config: plain nested mapping; ``config["model"]`` should hold the
            :func:`~memnav_rl.modules.make_policy` keyword arguments (with ``"arch"``).
        counters: step counters, e.g. ``{"frames": 5000, "updates": 100}``.

    >>> import tempfile, os, torch
    >>> net = torch.nn.Linear(3, 2)
    >>> opt = torch.optim.RMSprop(net.parameters(), lr=1e-4)
    >>> d = tempfile.mkdtemp()
    >>> p = save_checkpoint(os.path.join(d, "last.pt"), net, opt, {"model": {}}, {"frames": 10})
    >>> load_checkpoint(p)["counters"]
    {'frames': 10}
    """
    if not isinstance(policy, nn.Module):
        raise TypeError(f"policy must be a torch.nn.Module, got {type(policy).__name__}")
    if optimizer is not None and not isinstance(optimizer, torch.optim.Optimizer):
        raise TypeError(
            f"optimizer must be a torch.optim.Optimizer or None, got {type(optimizer).__name__}"
        )
    if not isinstance(config, Mapping):
        raise TypeError(f"config must be a mapping, got {type(config).__name__}")
    if not isinstance(counters, Mapping):
        raise TypeError(f"counters must be a mapping, got {type(counters).__name__}")
    payload = {
        "format": CHECKPOINT_FORMAT,
        "version": CHECKPOINT_VERSION,
        "model": {k: v.detach().cpu() for k, v in policy.state_dict().items()},
        "optimizer": None if optimizer is None else _plain(optimizer.state_dict(), "optimizer"),
        "config": _plain(config, "config"),
        "counters": _plain(counters, "counters"),
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint` (``weights_only=True``).

    Returns the dictionary with keys ``model``, ``optimizer``, ``config``, ``counters``
    (plus ``format`` and ``version``). Raises ``FileNotFoundError`` for a missing file and
    ``ValueError`` naming the problem for a corrupt, foreign or incomplete file.

    >>> import tempfile, os
    >>> bad = os.path.join(tempfile.mkdtemp(), "bad.pt")
    >>> _ = open(bad, "wb").write(b"not a checkpoint")
    >>> load_checkpoint(bad)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: checkpoint ... could not be read (corrupt or not a torch file): ...
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint path {str(path)!r} does not exist or is not a file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # torch raises several types for truncated / foreign files
        raise ValueError(
            f"checkpoint {str(path)!r} could not be read (corrupt or not a torch file): "
            f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
        ) from err
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        found = ckpt.get("format") if isinstance(ckpt, dict) else type(ckpt).__name__
        raise ValueError(
            f"checkpoint {str(path)!r} is not a memnav_rl checkpoint: format is {found!r}, "
            f"expected {CHECKPOINT_FORMAT!r}"
        )
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise ValueError(f"checkpoint {str(path)!r} lacks the entries {missing}")
    if ckpt["version"] != CHECKPOINT_VERSION:
        raise ValueError(
            f"checkpoint {str(path)!r} has version {ckpt['version']!r}; this code reads "
            f"version {CHECKPOINT_VERSION}"
        )
    return ckpt


def _check_state_dict(
    state: Mapping[str, torch.Tensor], module: nn.Module, source: str
) -> None:
    """Raise ``ValueError`` naming missing/unexpected keys and shape mismatches."""
    expected = module.state_dict()
    missing = sorted(set(expected) - set(state))
    unexpected = sorted(set(state) - set(expected))
    shapes = [
        f"{k}: checkpoint {tuple(state[k].shape)} vs model {tuple(expected[k].shape)}"
        for k in expected
        if k in state and tuple(state[k].shape) != tuple(expected[k].shape)
    ]
    problems = []
    if missing:
        problems.append(f"missing keys {missing[:8]}{' ...' if len(missing) > 8 else ''}")
    if unexpected:
        problems.append(
            f"unexpected keys {unexpected[:8]}{' ...' if len(unexpected) > 8 else ''}"
        )
    if shapes:
        problems.append(f"shape mismatches {shapes[:8]}{' ...' if len(shapes) > 8 else ''}")
    if problems:
        raise ValueError(
            f"checkpoint {source} does not match the model ({type(module).__name__}): "
            + "; ".join(problems)
        )


def restore_checkpoint(
    path: str | os.PathLike,
    policy: nn.Module,
    optimizer: torch.optim.Optimizer | None = None,
    *,
    arch: str | None = None,
) -> dict[str, Any]:
    """Load a checkpoint's weights (and optimizer state) into existing objects.

    Args:
        path: a file written by :func:`save_checkpoint`.
        policy: receives ``checkpoint["model"]`` (keys and shapes must match exactly).
        optimizer: if given, receives ``checkpoint["optimizer"]`` (parameter groups must
            match in number and size).
        arch: if given, must equal ``checkpoint["config"]["model"]["arch"]``.

    Returns the checkpoint dictionary (config and counters for resuming).

    >>> import tempfile, os, torch
    >>> net = torch.nn.Linear(3, 2)
    >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "c.pt"), net, None, {}, {"updates": 3})
    >>> restore_checkpoint(p, torch.nn.Linear(3, 2))["counters"]["updates"]
    3
    >>> restore_checkpoint(p, torch.nn.Linear(4, 2))  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: checkpoint ... does not match the model (Linear): shape mismatches ['weight: checkpoint (2, 3) vs model (2, 4)']
    """
    ckpt = load_checkpoint(path)
    source = repr(str(path))
    if arch is not None:
        saved = (ckpt["config"].get("model") or {}).get("arch")
        if saved != arch:
            raise ValueError(
                f"checkpoint {source} was trained with model.arch={saved!r}, but arch={arch!r} "
                "was requested"
            )
    _check_state_dict(ckpt["model"], policy, source)
    policy.load_state_dict(ckpt["model"])
    if optimizer is not None:
        saved_opt = ckpt["optimizer"]
        if saved_opt is None:
            raise ValueError(f"checkpoint {source} holds no optimizer state to restore")
        got = [len(g["params"]) for g in saved_opt["param_groups"]]
        want = [len(g["params"]) for g in optimizer.param_groups]
        if got != want:
            raise ValueError(
                f"checkpoint {source} optimizer has parameter groups of sizes {got}, the "
                f"optimizer given has {want}"
            )
        try:
            optimizer.load_state_dict(saved_opt)
        except (ValueError, KeyError, RuntimeError) as err:
            raise ValueError(
                f"checkpoint {source} optimizer state does not fit the optimizer "
                f"({type(optimizer).__name__}): {err}"
            ) from err
    return ckpt


def load_policy(path: str | os.PathLike) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild a trained policy from a checkpoint: ``make_policy(**config["model"])``.

    Returns ``(policy, config)``; the policy is in eval mode. Raises ``ValueError`` if
    the checkpoint has no ``config["model"]["arch"]`` or its weights do not fit the
    rebuilt network.

    >>> import tempfile, os
    >>> from memnav_rl.modules import make_policy
    >>> net = make_policy("ff")
    >>> p = save_checkpoint(os.path.join(tempfile.mkdtemp(), "ff.pt"), net, None,
    ...                     {"model": {"arch": "ff"}}, {"frames": 0})
    >>> policy, config = load_policy(p)
    >>> config["model"]["arch"]
    'ff'
    """
    from memnav_rl.modules import make_policy

    ckpt = load_checkpoint(path)
    model_cfg = ckpt["config"].get("model") if isinstance(ckpt["config"], dict) else None
    if not isinstance(model_cfg, dict) or "arch" not in model_cfg:
        raise ValueError(
            f"checkpoint {str(path)!r} has no config['model']['arch']; found config "
            f"keys {sorted(ckpt['config']) if isinstance(ckpt['config'], dict) else ckpt['config']!r}"
        )
    policy = make_policy(**model_cfg)
    _check_state_dict(ckpt["model"], policy, repr(str(path)))
    policy.load_state_dict(ckpt["model"])
    policy.eval()
    return policy, ckpt["config"]
