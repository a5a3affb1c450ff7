"""Training checkpoints: model, optimizer, config and counters in one safe file.

A checkpoint is a plain dictionary saved with :func:`torch.save` and read back with
``torch.load(weights_only=True)``, so it holds only tensors, numbers, strings, lists and
dicts (no pickled classes)::

    {"format": "memnav_rl.checkpoint", "version": 1,
     "model": policy.state_dict(), "optimizer": optimizer.state_dict() or None,
     "optimizer_class": "RMSprop" | "Adam" | ... | None,
     "config": {"model": {"arch": ..., <make_policy kwargs>}, ...},
     "counters": {"frames": int, "updates": int, ...}}

``config["model"]`` holds the keyword arguments of :func:`memnav_rl.modules.make_policy`,
so :func:`load_policy` can rebuild the network without the training script.
``optimizer_class`` (absent from older files) lets :func:`restore_checkpoint` refuse an
optimizer of another kind before any step is taken.

Loading refuses a file that is not such a dictionary (without relaying torch's advice to
load it unsafely) and a checkpoint whose weights or optimizer state hold NaN or inf,
naming the tensor.
"""

from __future__ import annotations

import os
import pickle
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

__all__ = [
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "ensure_writable_dir",
    "load_checkpoint",
    "load_policy",
    "remove_stale_temps",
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
        "optimizer_class": None if optimizer is None else type(optimizer).__name__,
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
    (plus ``format``, ``version`` and, in files of this version, ``optimizer_class``).
    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the problem
    for a corrupt, foreign or incomplete file, and for NaN or inf in a weight or in the
    optimizer state (naming the tensor).

    >>> import tempfile, os
    >>> bad = os.path.join(tempfile.mkdtemp(), "bad.pt")
    >>> _ = open(bad, "wb").write(b"not a checkpoint")
    >>> load_checkpoint(bad)  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ValueError: checkpoint ... could not be read (corrupt or not a torch file)
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint path {str(path)!r} does not exist or is not a file")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's refusal advises loading the file unsafely: that advice is not relayed.
        if "weights only load failed" not in str(err).lower():
            raise ValueError(
                f"checkpoint {str(path)!r} could not be read (corrupt or not a torch file): "
                f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
            ) from err
        if "unsupported global" in str(err).lower():  # it pickles Python objects
            raise ValueError(f"checkpoint {str(path)!r} is not a memnav_rl checkpoint") from None
        raise ValueError(
            f"checkpoint {str(path)!r} could not be read (corrupt or not a torch file)"
        ) from None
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
    for name, tensor in _tensors(ckpt["model"], "model", ckpt["optimizer"]):
        if (tensor.is_floating_point() or tensor.is_complex()) and not bool(
            torch.isfinite(tensor).all()
        ):
            nan = int(torch.isnan(tensor).sum())
            inf = int(torch.isinf(tensor).sum())
            raise ValueError(
                f"checkpoint {str(path)!r} holds non-finite values in {name} "
                f"({nan} NaN and {inf} inf of {tensor.numel()} entries); refusing to load it"
            )
    return ckpt


def _tensors(model: Any, where: str, optimizer: Any = None) -> Iterator[tuple[str, torch.Tensor]]:
    """``(name, tensor)`` of every tensor of the model weights, then of the optimizer state."""
    if isinstance(model, Mapping):
        for key, value in model.items():
            if isinstance(value, torch.Tensor):
                yield f"{where} tensor {key!r}", value
    if isinstance(optimizer, Mapping) and isinstance(optimizer.get("state"), Mapping):
        for index, state in optimizer["state"].items():
            if isinstance(state, Mapping):
                for key, value in state.items():
                    if isinstance(value, torch.Tensor):
                        yield f"optimizer state {key!r} of parameter {index}", value


def ensure_writable_dir(path: str | os.PathLike, what: str = "output folder") -> Path:
    """Create ``path`` (and its parents) and check that a file can be written in it.

    Called before long work starts (training, evaluation), so an unwritable output folder
    fails at once instead of after the work. ``what`` names the setting in the error,
    e.g. ``"--out"`` or ``"logger.log_dir"``. Returns the path; raises ``ValueError``
    naming ``what``, the path and the reason.

    >>> import tempfile, os
    >>> d = ensure_writable_dir(os.path.join(tempfile.mkdtemp(), "a", "b"), "--out")
    >>> d.is_dir()
    True
    """
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-check.", dir=path)
        os.close(fd)
        os.remove(probe)
    except OSError as err:
        reason = err.strerror or type(err).__name__
        raise ValueError(
            f"{what} {str(path)!r} is not a writable folder ({reason}); choose another one"
        ) from None
    return path


def remove_stale_temps(folder: str | os.PathLike) -> list[Path]:
    """Delete the ``*.pt.*.tmp`` files that an interrupted :func:`save_checkpoint` left.

    A save killed between writing its temporary file and renaming it (``SIGKILL``, power
    loss) leaves ``last.pt.<random>.tmp`` beside the checkpoints; the trainer calls this
    when it starts. Returns the removed paths.
    """
    folder = Path(folder)
    removed = []
    if folder.is_dir():
        for tmp in folder.glob("*.pt.*.tmp"):
            try:
                tmp.unlink()
                removed.append(tmp)
            except FileNotFoundError:
                pass
    return removed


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
        optimizer: if given, receives the running state of ``checkpoint["optimizer"]``
            (moments, step counts). It must be of the checkpoint's kind (an ``Adam``
            checkpoint is refused by an ``RMSprop``, before any step) and its parameter
            groups must match in number and size. Its own hyperparameters (``lr``,
            ``eps``, ...) are kept: a changed value is applied, and listed in the
            returned ``"optimizer_changes"``.
        arch: if given, must equal ``checkpoint["config"]["model"]["arch"]``.

    Returns the checkpoint dictionary (config and counters for resuming), with
    ``"optimizer_changes"``: one ``{"group": i, "key": name, "checkpoint": old,
    "applied": new}`` per hyperparameter that differs from the checkpoint's (empty
    without an optimizer).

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
    changes: list[dict[str, Any]] = []
    if optimizer is not None:
        saved_opt = ckpt["optimizer"]
        if saved_opt is None:
            raise ValueError(f"checkpoint {source} holds no optimizer state to restore")
        _check_optimizer_kind(ckpt, optimizer, source)
        got = [len(g["params"]) for g in saved_opt["param_groups"]]
        want = [len(g["params"]) for g in optimizer.param_groups]
        if got != want:
            raise ValueError(
                f"checkpoint {source} optimizer has parameter groups of sizes {got}, the "
                f"optimizer given has {want}"
            )
        given = [{k: v for k, v in g.items() if k != "params"} for g in optimizer.param_groups]
        try:
            optimizer.load_state_dict(saved_opt)
        except (ValueError, KeyError, RuntimeError) as err:
            raise ValueError(
                f"checkpoint {source} optimizer state does not fit the optimizer "
                f"({type(optimizer).__name__}): {err}"
            ) from err
        # load_state_dict also overwrote the hyperparameters: the ones asked for win.
        for i, (group, wanted) in enumerate(zip(optimizer.param_groups, given)):
            for key, value in wanted.items():
                if not _same(group.get(key), value):
                    changes.append(
                        {"group": i, "key": key, "checkpoint": group.get(key), "applied": value}
                    )
                group[key] = value
    policy.load_state_dict(ckpt["model"])
    ckpt["optimizer_changes"] = changes
    return ckpt


def _same(a: Any, b: Any) -> bool:
    """Equality of two hyperparameter values (numbers, tuples, tensors)."""
    if isinstance(a, torch.Tensor) or isinstance(b, torch.Tensor):
        try:
            return bool(torch.equal(torch.as_tensor(a), torch.as_tensor(b)))
        except (TypeError, RuntimeError):
            return False
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    return a == b


def _check_optimizer_kind(
    ckpt: Mapping[str, Any], optimizer: torch.optim.Optimizer, source: str
) -> None:
    """Refuse an optimizer of another kind than the checkpoint's.

    Files of this version name the class; for older files the hyperparameter names of
    the first parameter group stand in (``betas`` for Adam, ``alpha`` for RMSprop, ...).
    """
    kind = type(optimizer).__name__
    saved_kind = ckpt.get("optimizer_class")
    if saved_kind is not None:
        if saved_kind != kind:
            raise ValueError(
                f"checkpoint {source} holds the state of the optimizer {saved_kind}, but the "
                f"optimizer given is {kind}; resume with {saved_kind} (the running averages "
                "of one kind mean nothing to another)"
            )
        return
    saved_groups = ckpt["optimizer"].get("param_groups") or [{}]
    saved_keys = set(saved_groups[0]) - {"params"}
    keys = set(optimizer.param_groups[0]) - {"params"}
    if saved_keys != keys:
        raise ValueError(
            f"checkpoint {source} holds optimizer hyperparameters {sorted(saved_keys)}, the "
            f"optimizer given ({kind}) has {sorted(keys)}: it was saved by another kind of "
            "optimizer; resume with the one it was trained with"
        )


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
    # A checkpoint keeps tuples as lists: a nested tensordict key (``features_key=("a",
    # "b")``) comes back as a list, which make_policy would refuse as a key.
    model_cfg = {k: tuple(v) if k.endswith("_key") and isinstance(v, list) else v
                 for k, v in model_cfg.items()}
    policy = make_policy(**model_cfg)
    _check_state_dict(ckpt["model"], policy, repr(str(path)))
    policy.load_state_dict(ckpt["model"])
    policy.eval()
    return policy, ckpt["config"]
