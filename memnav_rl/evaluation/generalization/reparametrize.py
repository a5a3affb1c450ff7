"""Reparametrizations of a policy that leave every logit unchanged (paper §VI, Table II).

For a network whose last upstream layer is Linear + ReLU, Ψ = ReLU(Wz + b), and whose readout
is linear, logits = AΨ + a, scaling unit j of that layer by s_j > 0 (row j of W and b_j) and
column j of A by 1/s_j gives the same logits for every input, since ReLU(s·u) = s·ReLU(u) for
s > 0: the policy acts exactly as before, while its features Ψ_j are s_j times larger. A
measure computed on Ψ that changes under such a rescaling is a property of the
parametrization, not of the policy. FF, DNC, the regularized DNC and the windowed
transformer and LRU (their fourth layer) have such a layer; the LSTM's and the GRU's
features are their recurrent output (o ⊙ tanh c, and the GRU's convex mix of tanh values),
bounded in (−1, 1) and fed back into the recurrence, so no such rescaling exists for them.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import unravel_key
from torch import nn

__all__ = ["feature_layers", "rescale_features"]


def _features_key(policy: nn.Module) -> Any:
    config = getattr(policy, "config", None) or {}
    return unravel_key(config.get("features_key", "features"))


def feature_layers(policy: nn.Module) -> tuple[nn.Linear | None, nn.Linear]:
    """The last upstream Linear (followed by ReLU) that writes ``"features"``, and the readout.

    Returns ``(upstream, readout)``: ``upstream`` is the ``nn.Linear`` whose ReLU output is
    the features Ψ [*B, H], or ``None`` where the features come from something else (the
    LSTM's or GRU's recurrent output); ``readout`` the ``nn.Linear`` from Ψ to the logits
    [*B, A]. Raises ``ValueError`` for a policy without a linear readout over its features
    (a continuous head, a foreign module).

    >>> from memnav_rl.modules import make_policy
    >>> up, out = feature_layers(make_policy("ff"))
    >>> up.out_features, tuple(out.weight.shape)
    (128, (4, 128))
    >>> feature_layers(make_policy("lstm"))[0] is None
    True
    """
    key = _features_key(policy)
    upstream, readout = None, None
    found_writer = False
    for module in policy.modules():
        # the leaves of the policy's graph (not the sequences that chain them)
        if not isinstance(module, TensorDictModuleBase) or isinstance(module, TensorDictSequential):
            continue
        outs = [unravel_key(k) for k in module.out_keys]
        ins = [unravel_key(k) for k in module.in_keys]
        inner = module.module if isinstance(module, TensorDictModule) else None
        if key in outs:
            found_writer = True
            layers = list(inner) if isinstance(inner, nn.Sequential) else []
            if len(layers) >= 2 and isinstance(layers[-1], nn.ReLU) and isinstance(layers[-2], nn.Linear):
                upstream = layers[-2]
        if ins == [key] and isinstance(inner, nn.Linear):
            readout = inner
    if readout is None or not found_writer:
        raise ValueError(
            f"policy must write {key!r} and read it with a linear readout to the logits "
            f"(make_policy's discrete head); got a {type(policy).__name__} without one"
        )
    return upstream, readout


def rescale_features(policy: nn.Module, scale: float | torch.Tensor) -> nn.Module:
    """A copy of ``policy`` whose features are ``scale`` times larger and whose logits are the same.

    Args:
        policy: a discrete policy from :func:`~memnav_rl.modules.make_policy` whose last upstream
            layer is Linear + ReLU (``"ff"``, ``"dnc"``, ``"dnc_reg"``, ``"transformer"``, ``"lru"``).
        scale: s > 0, one factor for every unit, or [H] positive factors, one per unit.

    Returns:
        The rescaled copy (``policy`` itself is unchanged): row j of the upstream layer's
        weight and its bias j times s_j, column j of the readout's weight divided by s_j.

    Raises:
        ValueError: a scale that is not positive and finite, of the wrong length, or a
            policy whose features are not a Linear + ReLU output (the LSTM's, the GRU's).

    >>> from memnav_rl.modules import make_policy
    >>> from tensordict import TensorDict
    >>> net = make_policy("ff")
    >>> obs = torch.randn(3, 145, generator=torch.Generator().manual_seed(0))
    >>> td = TensorDict({"observation": obs}, [3])
    >>> big = rescale_features(net, 10.0)
    >>> a, b = net(td.clone()), big(td.clone())
    >>> torch.allclose(a["logits"], b["logits"], atol=1e-5)
    True
    >>> torch.allclose(10 * a["features"], b["features"], rtol=1e-5, atol=1e-5)
    True
    """
    upstream, _ = feature_layers(policy)
    if upstream is None:
        raise ValueError(
            f"{getattr(policy, 'arch', type(policy).__name__)!r}: the features are not the output "
            "of a Linear + ReLU layer (the LSTM's and GRU's are their bounded recurrent output, "
            "fed back into the recurrence), so no rescaling leaves the logits unchanged"
        )
    width = upstream.out_features
    s = torch.as_tensor(scale, dtype=torch.float64)
    if s.ndim == 0:
        s = s.expand(width)
    if s.shape != (width,):
        raise ValueError(f"scale must be a number or [{width}] factors, got shape {tuple(s.shape)}")
    if not bool(torch.isfinite(s).all()) or not bool((s > 0).all()):
        raise ValueError(f"scale must be finite and > 0 (ReLU commutes only with positive factors), got min {float(s.min())}")
    twin = copy.deepcopy(policy)
    up2, out2 = feature_layers(twin)
    with torch.no_grad():
        f = s.to(up2.weight.dtype)
        up2.weight.mul_(f[:, None])
        if up2.bias is not None:
            up2.bias.mul_(f)
        out2.weight.div_(f[None, :])
    return twin
