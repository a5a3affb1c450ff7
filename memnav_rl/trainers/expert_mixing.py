"""Expert mixing: DAgger's acting policy pi_i = beta_i * expert + (1 - beta_i) * policy.

:class:`LinearBeta` is a beta schedule (the expert's share, linear in frames);
:class:`ExpertMixing` is the acting policy of the workers: the network, its action
replaced by the expert's with probability ``beta`` per environment and step, stamped with
the version of the weights that acted. ``beta = 0`` is the paper (the policy always acts;
Algorithm 1 labels every visited state with the expert's action all the same).

With ``noise > 0`` the acting action, whoever chose it, is replaced by a uniform draw
from the action spec with that probability per environment and step: noise injected into
the acting policy, as DART does into the supervisor's (Laskey et al. 2017, "DART: Noise
Injection for Robust Imitation Learning"). The visited states then include the recoveries
from actions neither the expert nor the policy would take, and each is labelled by the
expert as any other. ``noise_on="expert"`` draws the noise only on the steps the expert
was to act, as DART does: the noise then fades with ``beta``, and once the policy alone
acts no random action is taken.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Composite, TensorSpec

__all__ = ["NOISE_ON", "ExpertMixing", "LinearBeta"]

NOISE_ON: tuple[str, ...] = ("all", "expert")
"""Where :class:`ExpertMixing`'s noise may replace the acting action: on every step, or
only on the steps the expert was to act (DART's noise in the supervisor)."""


class LinearBeta:
    """A beta schedule: the expert's share of the acting policy, linear in frames.

    ``beta(frames) = start + (end - start) * min(frames / frames_to_end, 1)``. DAgger's
    mixture ``pi_i = beta_i * expert + (1 - beta_i) * policy`` is applied per step.
    ``LinearBeta(0.0, 0.0, 1)`` is the paper (the policy always acts).

    >>> beta = LinearBeta(start=1.0, end=0.0, frames_to_end=1000)
    >>> beta(0), beta(500), beta(5000)
    (1.0, 0.5, 0.0)
    """

    def __init__(self, start: float = 1.0, end: float = 0.0, frames_to_end: int = 1) -> None:
        for name, value in (("start", start), ("end", end)):
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise TypeError(f"{name} must be a float in [0, 1], got {value!r}")
            if not 0.0 <= float(value) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1], got {value!r}")
        if not isinstance(frames_to_end, int) or isinstance(frames_to_end, bool):
            raise TypeError(f"frames_to_end must be a positive int, got {frames_to_end!r}")
        if frames_to_end < 1:
            raise ValueError(f"frames_to_end must be >= 1, got {frames_to_end}")
        self.start, self.end, self.frames_to_end = float(start), float(end), frames_to_end

    def __call__(self, frames: int) -> float:
        if frames < 0:
            raise ValueError(f"frames must be >= 0, got {frames}")
        frac = min(frames / self.frames_to_end, 1.0)
        return self.start + (self.end - self.start) * frac

    def __repr__(self) -> str:
        return f"LinearBeta(start={self.start}, end={self.end}, frames_to_end={self.frames_to_end})"


def _check_noise_on(value: str) -> str:
    if value not in NOISE_ON:
        raise ValueError(f"noise_on must be one of {NOISE_ON}, got {value!r}")
    return value


def _check_noise(value: float) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
        raise ValueError(f"noise must be a float in [0, 1], got {value!r}")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"noise must lie in [0, 1], got {value!r}")
    return float(value)


def _action_spec_of(policy: TensorDictModuleBase) -> TensorSpec | None:
    """``policy.spec["action"]`` (a ProbabilisticActor's), or ``None``."""
    spec = getattr(policy, "spec", None)
    if spec is None:
        return None
    if isinstance(spec, Composite):
        return spec.get("action", None)
    return spec


def _check_beta(value: float, frames: int) -> float:
    if not isinstance(value, (int, float)) or isinstance(value, bool) or math.isnan(value):
        raise TypeError(f"the beta schedule returned {value!r} at frames={frames}; expected a float")
    if not 0.0 <= value <= 1.0:
        raise ValueError(f"the beta schedule returned {value} at frames={frames}; expected [0, 1]")
    return float(value)


class ExpertMixing(TensorDictModuleBase):
    """The acting policy of a worker: the network, mixed with the expert with prob. ``beta``.

    Runs ``policy`` (so its recurrent state advances every step), then, per environment
    and step, replaces ``"action"`` by ``"expert_action"`` (``expert_key``: e.g. the SE(2)
    expert's ``"expert_primitive"``) with probability ``beta``; a continuous action
    ``[*B, A]`` is replaced whole. With probability ``noise`` the action is then replaced
    by ``action_spec.rand()`` (default: the policy's own ``spec["action"]``, as
    ``make_policy``'s actors have; module doc): on any step with ``noise_on="all"``, only
    on a step the expert was to act with ``noise_on="expert"``. Writes
    ``"policy_version"`` ``[*B]`` int64, the number of updates behind the weights that
    acted, ``"expert_acted"`` ``[*B]`` bool (the expert's action was taken) and, with
    ``noise > 0`` or ``mark_noise=True``, ``"noise_acted"`` ``[*B]`` bool (a random action
    was; all False while ``noise`` is 0, with no draw). ``mark_noise`` (default: ``noise >
    0``) is for a noise that a schedule moves: the key is then in every step's output, also
    while the noise is 0. ``beta``, ``noise`` and ``version`` are buffers, so they travel to
    the workers with the weights.

    Raises:
        ValueError: for ``beta`` or ``noise`` outside ``[0, 1]``, ``noise > 0`` or
            ``mark_noise`` without an action spec to draw from, or ``noise_on`` not in
            :data:`NOISE_ON`.

    >>> import torch
    >>> from tensordict import TensorDict
    >>> from tensordict.nn import TensorDictModule
    >>> net = TensorDictModule(lambda x: torch.zeros(x.shape[0], dtype=torch.long),
    ...                        ["observation"], ["action"])
    >>> mix = ExpertMixing(net, beta=1.0)
    >>> td = mix(TensorDict({"observation": torch.zeros(3, 145),
    ...                      "expert_action": torch.tensor([1, 2, 3])}, [3]))
    >>> td["action"].tolist(), td["policy_version"].tolist()
    ([1, 2, 3], [0, 0, 0])
    """

    def __init__(
        self,
        policy: TensorDictModuleBase,
        beta: float = 0.0,
        expert_key: Any = "expert_action",
        noise: float = 0.0,
        action_spec: TensorSpec | None = None,
        noise_on: str = "all",
        mark_noise: bool | None = None,
    ) -> None:
        super().__init__()
        self.noise_on = _check_noise_on(noise_on)
        self.policy = policy
        self.expert_key = expert_key
        self.register_buffer("beta", torch.tensor(_check_beta(beta, 0)))
        self.register_buffer("noise", torch.tensor(_check_noise(noise)))
        self.register_buffer("version", torch.zeros((), dtype=torch.int64))
        self.action_spec = action_spec if action_spec is not None else _action_spec_of(policy)
        self.mark_noise = float(self.noise) > 0 if mark_noise is None else bool(mark_noise)
        if (float(self.noise) > 0 or self.mark_noise) and self.action_spec is None:
            raise ValueError(
                f"noise={noise} needs an action spec to draw random actions from: pass "
                "action_spec, or use a policy with spec['action'] (make_policy's actors)"
            )
        in_keys = list(policy.in_keys)
        if expert_key not in in_keys:
            in_keys.append(expert_key)
        self.in_keys = in_keys
        self.out_keys = [*policy.out_keys, "policy_version", "expert_acted"]
        if float(self.noise) > 0 or self.mark_noise:
            self.out_keys.append("noise_acted")

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.policy(tensordict)
        action = tensordict.get("action")
        batch = tensordict.batch_size  # one draw per env and step, also for [*B, A] actions
        beta = float(self.beta)
        if beta > 0.0:
            expert = tensordict.get(self.expert_key).to(action.dtype)
            take = torch.rand(batch, device=action.device) < beta
            wide = take.reshape(*batch, *([1] * (action.ndim - len(batch))))
            action = torch.where(wide, expert, action)
            tensordict.set("action", action)
        else:
            take = torch.zeros(batch, dtype=torch.bool, device=action.device)
        noise = float(self.noise)
        if noise > 0.0:  # no draws at 0: the acting policy stays what it was without noise
            swap = torch.rand(batch, device=action.device) < noise
            if self.noise_on == "expert":
                swap = swap & take
            random = self.action_spec.rand(batch).to(device=action.device, dtype=action.dtype)
            wide = swap.reshape(*batch, *([1] * (action.ndim - len(batch))))
            tensordict.set("action", torch.where(wide, random, action))
            take = take & ~swap
            tensordict.set("noise_acted", swap)
        elif self.mark_noise:  # a scheduled noise at 0: the key stays, no draw
            tensordict.set("noise_acted", torch.zeros(batch, dtype=torch.bool, device=action.device))
        tensordict.set("expert_acted", take)
        tensordict.set("policy_version", self.version.expand(batch).clone())
        return tensordict
