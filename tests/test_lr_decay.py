"""memnav_rl/trainers/lr_decay.py: the learning-rate factor against hand-worked values, and
the trainer applying it before each optimizer step (also after a resume)."""

import copy
import functools
import math

import pytest
import torch
from test_async_dagger import _env, _ff

from memnav_rl.trainers import AsyncDAgger, LRDecay


@pytest.mark.parametrize("end", [0.0, 0.2])
def test_factor_against_the_formula_by_hand(end):
    cosine, linear = LRDecay(400, "cosine", end), LRDecay(400, "linear", end)
    for frames, f in ((0, 0.0), (100, 0.25), (200, 0.5), (300, 0.75), (400, 1.0), (10_000, 1.0)):
        assert cosine(frames) == pytest.approx(end + (1 - end) * (1 + math.cos(math.pi * f)) / 2, abs=1e-15)
        assert linear(frames) == pytest.approx(1 - (1 - end) * f, abs=1e-15)
    # cos(pi/4) = sqrt(2)/2: a quarter of the way the cosine has fallen by (1 - sqrt(2)/2)/2
    assert cosine(100) == pytest.approx(1 - (1 - end) * (1 - math.sqrt(0.5)) / 2, abs=1e-15)
    values = [cosine(f) for f in range(0, 500, 7)]
    assert values == sorted(values, reverse=True) and values[-1] == end


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"frames_to_end": 0}, "frames_to_end must be a positive int, got 0"),
    ({"frames_to_end": 10, "shape": "step"}, r"shape must be one of \('cosine', 'linear'\), got 'step'"),
    ({"frames_to_end": 10, "end": 1.5}, r"end must be a fraction of the initial rate in \[0, 1\], got 1.5"),
])
def test_bad_settings_are_refused_by_name(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LRDecay(**kwargs)
    with pytest.raises(ValueError, match="frames must be >= 0"):
        LRDecay(10)(-1)


def _trainer(policy, total, schedule, **kwargs):
    return AsyncDAgger(policy, functools.partial(_env, 4), mode="single", frames_per_batch=20,
                       total_frames=total, optimizer=torch.optim.SGD(policy.parameters(), lr=0.5),
                       lr_schedule=schedule, progress_bar=False, **kwargs)


def test_each_step_is_taken_at_the_scheduled_rate():
    # SGD: the step of update k is -lr_k g_k, lr_k = 0.5 x factor(frames before update k)
    policy = _ff()
    schedule = LRDecay(40, "linear", end=0.5)
    trainer = _trainer(policy, 60, schedule)
    seen = []
    with trainer:
        for batch in trainer.collect():
            reference = copy.deepcopy(policy)
            losses = type(trainer.loss_module)(reference)(batch.clone())
            sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
            before = [p.detach().clone() for p in policy.parameters()]
            want_lr = 0.5 * schedule(int(trainer.counters["frames"]))
            out = trainer.update(batch)
            seen.append(out["lr"])
            for p, p0, q in zip(policy.parameters(), before, reference.parameters()):
                torch.testing.assert_close(p.detach() - p0, -want_lr * q.grad, rtol=1e-5, atol=1e-8)
    assert seen == pytest.approx([0.5, 0.375, 0.25])  # frames 0, 20, 40: factors 1, 0.75, 0.5


def test_a_resumed_run_continues_the_schedule_from_its_frames(tmp_path):
    schedule = LRDecay(80, "linear", end=0.0)
    first = _trainer(_ff(), 40, schedule, checkpoint_dir=tmp_path, config={"model": dict(_ff().config)})
    first.train()
    assert [h["lr"] for h in first.history] == pytest.approx([0.5, 0.375])
    policy = _ff()
    second = _trainer(policy, 80, schedule, config={"model": dict(policy.config)})
    second.resume(tmp_path / "last.pt")
    second.train()
    assert [h["lr"] for h in second.history] == pytest.approx([0.25, 0.125])  # not 0.5 again


def test_a_constant_rate_without_a_schedule_and_bad_schedules_refused():
    trainer = _trainer(_ff(), 40, None)
    trainer.train()
    assert [h["lr"] for h in trainer.history] == [0.5, 0.5]
    with pytest.raises(TypeError, match=r"lr_schedule must be a callable frames -> factor or None, got 0\.1"):
        _trainer(_ff(), 40, 0.1)
    with pytest.raises(ValueError, match=r"lr_schedule returned -1.0 at frames=0; expected a factor >= 0"):
        _trainer(_ff(), 20, lambda frames: -1.0).train()
