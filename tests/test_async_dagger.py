"""Tests for memnav_rl.trainers.async_dagger (AsyncDAgger, LinearBeta, ExpertMixing,
GreedyValidation)."""

import copy
import functools
import multiprocessing as mp
import statistics
import subprocess
import sys

import pytest
import torch
from reference import fail_after, toward_goal_action
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from memnav_rl.envs import GridNavEnv, MapSpec, map_set
from memnav_rl.experts import AStarExpert, ExpertPolicy
from memnav_rl.modules import make_policy
from memnav_rl.trainers import (
    AsyncDAgger,
    ExpertMixing,
    GreedyValidation,
    LinearBeta,
    load_checkpoint,
)

TRAIN = map_set("train")


def _env(batch_size: int = 8, maps=None, sampling: str = "random", seed: int | None = None):
    env = GridNavEnv(maps or TRAIN, batch_size=[batch_size], max_steps=100, sampling=sampling, seed=seed)
    return TransformedEnv(env, AStarExpert())


def _failing_env():
    env = _env(4)
    env.append_transform(fail_after(12, "env exploded on purpose in the worker"))
    return env


def _ff(seed=0, hidden=32):
    torch.manual_seed(seed)
    return make_policy("ff", hidden=hidden)


def _expert_driven_batch(envs: int = 16, steps: int = 60, seed: int = 123) -> TensorDict:
    """A fixed held-out set: the expert drives, so every state carries its own label."""
    with torch.no_grad():
        return _env(envs, seed=seed).rollout(steps, ExpertPolicy(), break_when_any_done=False)


def _held_out_score(policy, batch: TensorDict) -> tuple[float, float]:
    """Mean cross-entropy of the expert's label and greedy accuracy on ``batch``."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        out = policy(batch.clone())
    label = batch["expert_action"]
    log_p = torch.log_softmax(out["logits"], -1).gather(-1, label.unsqueeze(-1)).squeeze(-1)
    return -log_p.mean().item(), (out["action"] == label).float().mean().item()


def test_two_workers_lower_the_loss_raise_accuracy_and_advance_the_policy_version():
    held_out = _expert_driven_batch()
    assert bool(held_out["expert_reachable"].all())
    policy = _ff()
    ce0, acc0 = _held_out_score(policy, held_out)
    # beta = 1: the expert drives, so the workers' data come from one fixed distribution and
    # the curves measure learning, not the drift of the states an improving policy visits
    # (with beta = 0 and 120 updates that drift made the on-policy loss flat on some runs).
    trainer = AsyncDAgger(
        policy,
        functools.partial(_env, 8),
        num_workers=2,
        frames_per_batch=8 * 5,
        total_frames=8 * 5 * 120,
        optimizer=torch.optim.Adam(policy.parameters(), lr=3e-3),
        beta=1.0,
        progress_bar=False,
        seed=1,
    )
    out = trainer.train()
    hist = trainer.history
    assert out["updates"] == 120 and out["frames"] == 4800
    assert all(h["beta"] == 1.0 for h in hist)
    loss0 = statistics.mean(h["loss_objective"] for h in hist[:20])
    loss1 = statistics.mean(h["loss_objective"] for h in hist[-20:])
    assert loss1 < 0.9 * loss0, (loss0, loss1)
    # On held-out expert states (seeded apart from the workers' envs) the learner improved:
    # over six seeds the cross-entropy fell from 1.39 to at most 1.01 and accuracy rose by
    # at least 0.15; an untrained or frozen learner stays at ~ln 4 = 1.386.
    ce1, acc1 = _held_out_score(policy, held_out)
    assert ce1 < 0.85 * ce0, (ce0, ce1)
    assert acc1 > acc0 + 0.05, (acc0, acc1)
    # The workers acted with ever newer weights: the version stamped on their frames
    # rises with the learner's update counter and trails it by at most a few updates.
    # Timing decides which worker's batch comes next, so the bounds are on means and the
    # median: one worker stalled by the OS can hand in a single batch of any age.
    versions = [h["policy_version"] for h in hist]
    assert max(versions[-10:]) >= 100
    assert statistics.mean(versions[:10]) < statistics.mean(versions[50:60]) < statistics.mean(versions[-10:])
    assert statistics.median(h["policy_lag"] for h in hist[10:]) <= 3
    # shutdown leaves no process behind
    assert trainer.collector is None
    assert mp.active_children() == []


def test_a_raising_worker_surfaces_its_error_and_leaves_no_process():
    trainer = AsyncDAgger(
        _ff(),
        _failing_env,
        num_workers=1,
        frames_per_batch=4 * 5,
        total_frames=4 * 5 * 1000,
        progress_bar=False,
    )
    with pytest.raises(RuntimeError, match="env exploded on purpose in the worker"):
        trainer.train()
    assert trainer.collector is None
    assert mp.active_children() == []


class _ResetFails(GridNavEnv):
    """A GridNavEnv whose second reset raises (a worker that breaks at an episode start)."""

    def _reset(self, tensordict=None, **kwargs):
        self.resets = getattr(self, "resets", 0) + 1
        if self.resets > 1:
            raise RuntimeError("reset broke on purpose")
        return super()._reset(tensordict, **kwargs)


def test_a_workers_env_reports_its_failures_without_a_layer_of_its_own(tmp_path):
    """The env a worker builds (error reports on) is env_fn's env itself, stepping to the
    same outputs bit for bit; a failing step or reset leaves its traceback in the folder."""
    import os

    from memnav_rl.trainers.async_dagger import _EnvMaker

    def env_fn(cls=GridNavEnv, fail=None):
        env = TransformedEnv(cls(map_set("train")[:4], batch_size=[3], max_steps=8, seed=0),
                             AStarExpert())  # fmt: skip
        if fail is not None:
            env.append_transform(fail_after(fail, "step broke on purpose"))
        return env

    policy = _ff()
    made = _EnvMaker(env_fn, policy, error_dir=str(tmp_path), primer=False)()
    plain = env_fn()
    assert type(made) is TransformedEnv and isinstance(made.base_env, GridNavEnv)
    assert type(made.transform).__name__ == "AStarExpert"
    actions = torch.Generator().manual_seed(0)
    out = (made.reset(), plain.reset())
    for _ in range(20):
        action = torch.randint(4, (3,), generator=actions)
        steps = [e.step_and_maybe_reset(o.set("action", action)) for e, o in zip((made, plain), out)]
        for a, b in zip(*steps):
            assert set(a.keys(True, True)) == set(b.keys(True, True))
            for key in a.keys(True, True):
                assert torch.equal(a[key], b[key]), key
        out = (steps[0][1], steps[1][1])
    report = tmp_path / f"worker-{os.getpid()}.txt"
    assert not report.exists()
    failing = _EnvMaker(functools.partial(env_fn, fail=2), policy, str(tmp_path), primer=False)()
    td = failing.reset()
    with pytest.raises(RuntimeError, match="step broke on purpose"):
        for _ in range(3):
            td = failing.step(td.set("action", torch.zeros(3, dtype=torch.long)))["next"]
    assert "step broke on purpose" in report.read_text()
    report.unlink()
    failing = _EnvMaker(functools.partial(env_fn, _ResetFails), policy, str(tmp_path),
                        primer=False)()  # fmt: skip
    failing.reset()
    with pytest.raises(RuntimeError, match="reset broke on purpose"):
        failing.reset()
    assert "reset broke on purpose" in report.read_text()


_SIGINT_SCRIPT = """
import multiprocessing as mp, os, signal, time
from memnav_rl.trainers.async_dagger import _children_block_sigint

if __name__ == "__main__":
    got = []
    signal.signal(signal.SIGINT, lambda signum, frame: got.append(signum))
    with _children_block_sigint():
        with mp.get_context("spawn").Pool(1) as pool:  # its locks start the resource tracker
            child = pool.apply(signal.pthread_sigmask, (signal.SIG_BLOCK, []))
            os.kill(os.getpid(), signal.SIGINT)
            for _ in range(100):  # another thread takes it; our handler runs here
                if got:
                    break
                time.sleep(0.05)
    print(sorted(s.name for s in child), got, signal.pthread_sigmask(signal.SIG_BLOCK, []))
"""


def test_workers_started_in_the_block_are_born_with_sigint_blocked(tmp_path):
    # a fresh interpreter, so the resource tracker is not running yet: starting it used to
    # unblock SIGINT, and the workers were born able to raise KeyboardInterrupt
    script = tmp_path / "sigint.py"
    script.write_text(_SIGINT_SCRIPT)
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=120, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split() == ["['SIGINT']", "[2]", "set()"], done.stdout


def test_resume_continues_counters_and_optimizer_state(tmp_path):
    def make(total):
        policy = _ff()
        return AsyncDAgger(
            policy,
            functools.partial(_env, 4),
            mode="single",
            frames_per_batch=20,
            total_frames=total,
            optimizer=torch.optim.RMSprop(policy.parameters(), lr=1e-3),
            checkpoint_dir=tmp_path,
            config={"model": dict(policy.config)},
            progress_bar=False,
        )

    first = make(200)
    first.train()
    saved = load_checkpoint(tmp_path / "last.pt")
    assert saved["counters"]["frames"] == 200 and saved["counters"]["updates"] == 10
    second = make(400)
    second.resume(tmp_path / "last.pt")
    assert second.counters["updates"] == 10
    state = second.optimizer.state_dict()["state"]
    assert all(float(s["step"]) == 10 for s in state.values())
    for k, v in saved["model"].items():
        torch.testing.assert_close(second.policy.state_dict()[k], v)
    second.train()
    assert second.counters["frames"] == 400 and second.counters["updates"] == 20
    state = second.optimizer.state_dict()["state"]
    assert all(float(s["step"]) == 20 for s in state.values())  # RMSProp kept counting
    assert load_checkpoint(tmp_path / "last.pt")["counters"]["updates"] == 20
    # a checkpoint of another architecture is refused by name
    other = AsyncDAgger(
        make_policy("lstm", hidden=8), _env, mode="single", frames_per_batch=20,
        total_frames=40, config={"model": {"arch": "lstm"}}, progress_bar=False,
    )
    with pytest.raises(ValueError, match=r"model\.arch='ff', but arch='lstm'"):
        other.resume(tmp_path / "last.pt")


def test_beta_one_lets_the_expert_act_and_beta_zero_the_policy():
    for beta, expert_share in ((1.0, 1.0), (0.0, 0.0)):
        trainer = AsyncDAgger(
            _ff(), functools.partial(_env, 6), mode="single", frames_per_batch=30,
            total_frames=90, beta=beta, progress_bar=False,
        )
        with trainer:
            batches = list(trainer.collect())
        data = torch.cat([b.reshape(-1) for b in batches])
        assert float(data["expert_acted"].float().mean()) == expert_share
        agree = (data["action"] == data["expert_action"]).float().mean()
        if beta == 1.0:
            assert float(agree) == 1.0
            # driving by the expert never collides
            assert not bool((data["next", "reward"] < 0).any())
        else:
            assert float(agree) < 0.9


def test_linear_beta_schedule_and_its_errors():
    beta = LinearBeta(0.8, 0.2, 100)
    assert [beta(f) for f in (0, 50, 100, 1000)] == pytest.approx([0.8, 0.5, 0.2, 0.2])
    with pytest.raises(ValueError, match="start must lie in"):
        LinearBeta(1.5, 0.0, 10)
    with pytest.raises(ValueError, match="frames_to_end must be >= 1"):
        LinearBeta(1.0, 0.0, 0)
    with pytest.raises(TypeError, match="frames_to_end must be a positive int"):
        LinearBeta(1.0, 0.0, 2.5)
    with pytest.raises(ValueError, match=r"beta schedule returned 2.0 at frames=0; expected \[0, 1\]"):
        AsyncDAgger(_ff(), _env, mode="single", frames_per_batch=10, total_frames=10,
                    beta=lambda frames: 2.0 if frames == 0 else 0.0, progress_bar=False)
    late = AsyncDAgger(_ff(), _env, mode="single", frames_per_batch=10, total_frames=10,
                       beta=lambda frames: 0.0 if frames == 0 else -0.1, progress_bar=False)
    late.counters["frames"] = 10
    with pytest.raises(ValueError, match=r"returned -0.1 at frames=10"):
        late.push_weights()


def test_expert_mixing_mixes_per_step_with_probability_beta():
    net = make_policy("ff", hidden=8)
    mix = ExpertMixing(net, beta=0.5)
    torch.manual_seed(0)
    td = TensorDict({"observation": torch.randn(4000, 145),
                     "expert_action": torch.full((4000,), 3)}, [4000])
    out = mix(td)
    share = float(out["expert_acted"].float().mean())
    assert 0.46 < share < 0.54
    assert bool((out["action"][out["expert_acted"]] == 3).all())


def test_expert_mixing_replaces_a_continuous_action_whole_and_reads_expert_key():
    """Before the fix, a [B, 2] action drew one coin per component, mixing the expert's v
    with the policy's omega, and "expert_acted" came out [B, 2]."""
    net = make_policy("ff", obs_dim=145, num_actions=2, hidden=8, action="continuous",
                      action_low=[0.0, -1.0], action_high=[1.0, 1.0])
    mix = ExpertMixing(net, beta=0.5, expert_key="expert_vw")
    torch.manual_seed(0)
    td = TensorDict({"observation": torch.randn(4000, 145),
                     "expert_vw": torch.tensor([0.25, -0.75]).expand(4000, 2).clone()}, [4000])
    out = mix(td)
    acted = out["expert_acted"]
    assert acted.shape == (4000,) and out["policy_version"].shape == (4000,)
    assert 0.46 < float(acted.float().mean()) < 0.54
    expert_rows = (out["action"] == torch.tensor([0.25, -0.75])).all(-1)
    assert torch.equal(expert_rows, acted)  # every row is all expert or all policy
    assert bool(((out["action"] >= torch.tensor([0.0, -1.0])) & (out["action"] <= 1.0)).all())


def test_greedy_validation_scores_the_expert_perfect_and_a_wall_walker_zero():
    maps = TRAIN[::8]
    val = GreedyValidation(functools.partial(_env, len(maps), maps, "cycle", 0), max_steps=100)
    res = val(ExpertPolicy())
    assert res == {"success": 1.0, "accuracy": 1.0, "accuracy_steps": 1.0,
                   "accuracy_episodes": 1.0, "episodes": float(len(maps))}

    class AlwaysUp(torch.nn.Module):
        in_keys, out_keys = ["observation"], ["action"]

        def forward(self, td):
            return td.set("action", torch.full(td.batch_size, 2, dtype=torch.long))

    up = val(AlwaysUp())
    assert up["success"] == 0.0 and up["accuracy"] < 0.5


def test_greedy_validation_counts_each_episode_until_it_ends_only():
    # The toward-goal policy, worked out by hand (tests/test_metrics.py): parallel walls
    # L=3 and L=5 reached in 8 and 10 steps, every step the expert's; the U's of L=7 and
    # L=9 walked into in 10 and 12 moves, 5 and 7 of them the expert's. The episodes end at
    # 8, 10, 10 and 12 steps; an env that finished early and was reset must not count.
    maps = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 7, 180),
            MapSpec("parallel_walls", 5, 90), MapSpec("cul_de_sac", 9, 270)]
    val = GreedyValidation(functools.partial(_env, 4, maps, "cycle", 0), max_steps=100)
    policy = TensorDictModule(toward_goal_action, ["position", "goal"], ["action"])
    pooled = (8 + 5 + 10 + 7) / (8 + 10 + 10 + 12)  # the agreeing steps over the counted ones
    assert val(policy) == {"success": 0.5, "accuracy": pooled, "accuracy_steps": pooled,
                           "accuracy_episodes": (8 / 8 + 5 / 10 + 10 / 10 + 7 / 12) / 4,
                           "episodes": 4.0}


def test_greedy_validation_groups_give_the_success_of_their_envs():
    # The same hand-worked four maps: the toward-goal policy solves both parallel walls
    # (envs 0 and 2) and walks into both U's (envs 1 and 3).
    maps = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 7, 180),
            MapSpec("parallel_walls", 5, 90), MapSpec("cul_de_sac", 9, 270)]
    env_fn = functools.partial(_env, 4, maps, "cycle", 0)
    policy = TensorDictModule(toward_goal_action, ["position", "goal"], ["action"])
    res = GreedyValidation(env_fn, 100, groups={"walls": [0, 2], "u": [1, 3], "mixed": [0, 1, 3]})(policy)
    assert (res["success_walls"], res["success_u"], res["success_mixed"]) == (1.0, 0.0, 1 / 3)
    assert res["success"] == 0.5  # the ungrouped keys are unchanged
    with pytest.raises(ValueError, match=r"groups\['far'\] names env 4, but the validation env has 4"):
        GreedyValidation(env_fn, 100, groups={"far": [4]})(policy)
    for bad in ([], [-1]):
        with pytest.raises(ValueError, match="non-empty list of env indices"):
            GreedyValidation(env_fn, 100, groups={"g": bad})


class _Scripted:
    """A validator whose success climbs 0.0, 0.5, 1.0, 1.0, ... one call after another."""

    def __init__(self):
        self.calls = 0

    def __call__(self, policy):
        self.calls += 1
        return {"success": min(1.0, 0.5 * (self.calls - 1)), "accuracy": 0.5}


def test_stop_at_ends_training_at_the_first_validation_that_reaches_the_target():
    clock = __import__("time").perf_counter() - 100.0  # a process that started 100 s ago
    trainer = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode="single", frames_per_batch=20,
        total_frames=400, validator=_Scripted(), validate_every=40,
        stop_at={"success": 0.5}, clock_start=clock, progress_bar=False,
    )
    trainer.train()
    # validations at 40 frames (0.0) and 80 frames (0.5 >= 0.5): 4 updates, not 20
    assert trainer.counters["frames"] == 80 and trainer.counters["updates"] == 4
    assert trainer.stop_reason == "target" and trainer.validator.calls == 2
    reached = trainer.target_reached
    assert (reached["frames"], reached["updates"], reached["success"]) == (80.0, 4, 0.5)
    assert 100.0 < reached["wall_s"] < 400.0
    # without stop_at the same run goes to total_frames
    plain = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode="single", frames_per_batch=20,
        total_frames=120, validator=_Scripted(), validate_every=40, progress_bar=False,
    )
    plain.train()
    assert plain.counters["frames"] == 120 and plain.target_reached is None


def test_stop_at_refuses_what_it_cannot_check():
    kwargs = dict(mode="single", frames_per_batch=20, total_frames=40, progress_bar=False)
    with pytest.raises(ValueError, match="stop_at needs a validator"):
        AsyncDAgger(_ff(), functools.partial(_env, 4), stop_at={"success": 0.9}, **kwargs)
    with pytest.raises(ValueError, match="non-empty mapping"):
        AsyncDAgger(_ff(), functools.partial(_env, 4), validator=_Scripted(), stop_at={}, **kwargs)
    trainer = AsyncDAgger(_ff(), functools.partial(_env, 4), validator=_Scripted(),
                          validate_every=20, stop_at={"success_u": 0.9}, **kwargs)
    with pytest.raises(KeyError, match=r"stop_at names \['success_u'\], which the validator does not report"):
        trainer.train()


def test_push_weights_sends_the_scheduled_beta_to_the_workers():
    # beta falls from 1 to 0 over the first 60 frames; each window is acted with the beta
    # pushed after the previous update: 1.0 (the start), 0.5 (30 frames), 0.0, 0.0
    trainer = AsyncDAgger(
        _ff(), functools.partial(_env, 6), mode="single", frames_per_batch=30,
        total_frames=120, beta=LinearBeta(1.0, 0.0, 60), progress_bar=False,
    )
    trainer.train()
    hist = trainer.history
    assert [h["beta"] for h in hist] == [1.0, 0.5, 0.0, 0.0]
    acted = [h["expert_acted"] for h in hist]
    assert acted[0] == 1.0 and acted[2] == acted[3] == 0.0
    assert 0.2 < acted[1] < 0.8  # 30 draws at 0.5


def test_the_pushed_weights_are_the_learners_current_ones_at_every_push():
    """The weights handed to the workers are built once and follow the learner in place
    (optimizer steps, beta, version); a replaced tensor rebuilds them. Each push equals a
    fresh TensorDict.from_module of the learner's acting copy, bit for bit."""
    from tensordict import TensorDict

    trainer = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode="single", frames_per_batch=20,
        total_frames=200, beta=LinearBeta(1.0, 0.0, 100), progress_bar=False,
    )  # fmt: skip
    actor = trainer._learner_actor
    pushed = []
    with trainer:
        for batch in trainer.collect():
            trainer.update(batch)
            trainer.push_weights()
            weights = trainer._acting_weights()
            fresh = TensorDict.from_module(actor).data
            assert set(weights.keys(True, True)) == set(fresh.keys(True, True))
            for key in fresh.keys(True, True):
                assert torch.equal(weights[key], fresh[key]), key
            pushed.append(weights)
            if len(pushed) == 3:  # a replaced parameter: the next push holds the new one
                readout = trainer.policy.module[0].module[-1].module
                readout.bias = torch.nn.Parameter(torch.full_like(readout.bias, 7.0))
                trainer.optimizer.add_param_group({"params": [readout.bias]})
    assert pushed[0] is pushed[1] is pushed[2] and pushed[3] is not pushed[2]
    assert float(pushed[-1]["beta"]) == 0.0 and int(pushed[-1]["version"]) == len(pushed)


def test_max_grad_norm_clips_the_update_to_that_norm():
    # With SGD at lr = 1 the update is minus the clipped gradient: -c g / |g| when |g| > c.
    # g is recomputed on a copy of the network from the same window.
    c = 1e-3
    policy = _ff()
    trainer = AsyncDAgger(
        policy, functools.partial(_env, 4), mode="single", frames_per_batch=20,
        total_frames=20, optimizer=torch.optim.SGD(policy.parameters(), lr=1.0),
        max_grad_norm=c, progress_bar=False,
    )
    with trainer:
        batch = next(iter(trainer.collect()))
        reference = copy.deepcopy(policy)
        losses = type(trainer.loss_module)(reference)(batch.clone())
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        grads = [p.grad.detach().clone() for p in reference.parameters()]
        norm = float(torch.linalg.vector_norm(torch.cat([g.reshape(-1) for g in grads])))
        before = [p.detach().clone() for p in policy.parameters()]
        out = trainer.update(batch)
    assert norm > 100 * c  # the clip is active
    assert out["grad_norm"] == pytest.approx(norm, rel=1e-5)
    step = torch.cat([(p.detach() - p0).reshape(-1) for p, p0 in zip(policy.parameters(), before)])
    want = torch.cat([(-c * g / norm).reshape(-1) for g in grads])
    # float32 weights of size ~0.1 carry steps to ~1e-8: compare the step as a whole
    assert float(torch.linalg.vector_norm(step)) == pytest.approx(c, rel=1e-3)
    torch.testing.assert_close(step, want, rtol=0, atol=1e-7)


def test_argument_errors_name_the_argument():
    with pytest.raises(ValueError, match="mode must be one of"):
        AsyncDAgger(_ff(), _env, mode="threads", frames_per_batch=10, total_frames=10)
    with pytest.raises(ValueError, match="frames_per_batch must be a positive int, got 0"):
        AsyncDAgger(_ff(), _env, frames_per_batch=0, total_frames=10)
    with pytest.raises(TypeError, match="env_fn must be callable"):
        AsyncDAgger(_ff(), "train", frames_per_batch=10, total_frames=10)
    with pytest.raises(ValueError, match="max_grad_norm must be > 0"):
        AsyncDAgger(_ff(), _env, frames_per_batch=10, total_frames=10, max_grad_norm=0.0)


def test_greedy_validation_takes_any_positive_step_limit_and_closes_its_env_once():
    """The default limit is 200 and one step is the least; after ``close()`` the env is
    closed, a second ``close()`` does nothing, and the next call builds a fresh env."""
    maps = TRAIN[:2]
    env_fn = functools.partial(_env, len(maps), maps, "cycle", 0)
    assert GreedyValidation(env_fn).max_steps == 200
    for bad in (0, 2.5):
        with pytest.raises(ValueError, match=f"max_steps must be a positive int, got {bad}"):
            GreedyValidation(env_fn, bad)
    val = GreedyValidation(env_fn, 1)
    first = val(ExpertPolicy())
    # one step each: the expert's first step agrees with itself and reaches no goal
    assert first == {"success": 0.0, "accuracy": 1.0, "accuracy_steps": 1.0,
                     "accuracy_episodes": 1.0, "episodes": 2.0}
    env = val._env
    val.close()
    assert env.is_closed and val._env is None
    val.close()
    assert val(ExpertPolicy()) == first and val._env is not env
    val.close()


@pytest.mark.parametrize("arch", ["dnc_reg", "lstm"])
def test_greedy_validation_on_the_running_envs_only_scores_as_the_whole_batch_loop(arch):
    """The validator calls a memory policy on the running envs only; its scores equal
    those of the loop that calls the policy on every env at every step (the computation
    before), on maps whose episodes end at different steps."""
    from memnav_rl.evaluation.rollout import rollout_episodes

    maps = TRAIN[::10]
    env_fn = functools.partial(_env, len(maps), maps, "cycle", 0)
    torch.manual_seed(3)
    policy = make_policy(arch, hidden=32)
    env = TransformedEnv(env_fn(), policy.make_tensordict_primer(), auto_unwrap=True)
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        whole = rollout_episodes(env, policy.eval(), 100)
    assert len(set(whole.steps.tolist())) > 2  # the batch shrinks along the way
    expected = {**whole.scores(), "episodes": float(len(maps))}
    assert GreedyValidation(env_fn, 100)(policy) == expected


# The hand-worked episodes of test_greedy_validation_counts_each_episode_until_it_ends_only:
# the toward-goal policy ends them after 8, 10, 10 and 12 steps (success on the two walls).
_ENDS_AT = [MapSpec("parallel_walls", 3, 0), MapSpec("cul_de_sac", 7, 180),
            MapSpec("parallel_walls", 5, 90), MapSpec("cul_de_sac", 9, 270)]


class _TowardGoal(torch.nn.Module):
    """The toward-goal policy that records the rows of each call and the exploration type
    it ran under; ``recurrent`` set as given (absent for None)."""

    in_keys, out_keys = ["position", "goal"], ["action"]

    def __init__(self, recurrent=None):
        super().__init__()
        self.rows, self.modes = [], set()
        if recurrent is not None:
            self.recurrent = recurrent

    def forward(self, td):
        from torchrl.envs.utils import exploration_type

        self.rows.append(int(td.batch_size[0]))
        self.modes.add(exploration_type())
        return td.set("action", toward_goal_action(td["position"], td["goal"]))


@pytest.mark.parametrize("recurrent", [True, False, None])
def test_greedy_validation_calls_a_memory_policy_on_the_running_envs_only(recurrent):
    # A policy with recurrent state sees the 4 envs for 8 steps, the 3 still running for 2,
    # the last one for 2 more; a feed-forward one (recurrent False, or no such attribute) the
    # whole batch at each of the 12 steps. The scores are the same, under DETERMINISTIC.
    val = GreedyValidation(functools.partial(_env, 4, _ENDS_AT, "cycle", 0), max_steps=100)
    policy = _TowardGoal(recurrent)
    res = val(policy)
    assert policy.rows == ([4] * 8 + [3] * 2 + [1] * 2 if recurrent else [4] * 12)
    assert policy.modes == {ExplorationType.DETERMINISTIC}
    assert (res["success"], res["accuracy"]) == (0.5, (8 + 5 + 10 + 7) / (8 + 10 + 10 + 12))


class _CloseCounted(GridNavEnv):
    """A grid env that is open until closed (as a batched or remote env is) and counts its
    ``close`` calls."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.is_closed, self.closes = False, 0

    def close(self, *, raise_if_closed: bool = True):
        self.closes += 1
        super().close(raise_if_closed=raise_if_closed)


def test_greedy_validation_closes_an_open_env_once():
    maps = TRAIN[:2]
    env = TransformedEnv(_CloseCounted(maps, batch_size=[2], max_steps=100, sampling="cycle", seed=0),
                         AStarExpert())
    val = GreedyValidation(lambda: env, 5)
    val(ExpertPolicy())
    assert not env.is_closed
    val.close()
    val.close()
    assert env.is_closed and env.base_env.closes == 1


@pytest.mark.parametrize("mode", ["single", "sync"])
def test_noise_reaches_the_acting_policy_wherever_it_runs(mode):
    # noise 1: every acting action is a random one, the expert's (beta 1) included, also in
    # the worker processes of mode="sync", which receive the acting copy whole
    trainer = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode=mode, num_workers=1, frames_per_batch=20,
        total_frames=40, beta=1.0, noise=1.0, progress_bar=False,
    )
    with trainer:
        batches = [batch for batch in trainer.collect()]
    assert batches and all(bool(b["noise_acted"].all()) for b in batches)
    assert not any(bool(b["expert_acted"].any()) for b in batches)
    # noise_on="expert" with beta 0: the policy alone acts, so no step is replaced; a worker
    # that lost the setting would replace every one
    dart = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode=mode, num_workers=1, frames_per_batch=20,
        total_frames=40, beta=0.0, noise=1.0, noise_on="expert", progress_bar=False,
    )
    with dart:
        batches = [batch for batch in dart.collect()]
    assert batches and not any(bool(b["noise_acted"].any()) for b in batches)
    # a schedule: noise 1 at frame 0, 0 from frame 20 on (LinearBeta); a weight push sets
    # the workers' noise to the schedule's value at the frames trained so far
    scheduled = AsyncDAgger(
        _ff(), functools.partial(_env, 4), mode=mode, num_workers=1, frames_per_batch=20,
        total_frames=200, beta=0.0, noise=LinearBeta(1.0, 0.0, 20), progress_bar=False,
    )
    shares = []
    with scheduled:
        for batch in scheduled.collect():
            shares.append(float(batch["noise_acted"].float().mean()))
            if len(shares) == 1:
                scheduled.counters["frames"] += 20
                scheduled.push_weights()
            if len(shares) == 4:  # a batch or two may have been collected before the push
                break
    assert shares[0] == 1.0 and shares[-1] == 0.0
    with pytest.raises(ValueError, match="noise schedule returned 2"):
        AsyncDAgger(_ff(), functools.partial(_env, 4), mode="single", frames_per_batch=20,
                    total_frames=40, noise=lambda frames: 2.0, progress_bar=False)
    with pytest.raises(ValueError, match="noise must lie in"):
        AsyncDAgger(_ff(), functools.partial(_env, 4), mode="single", frames_per_batch=20,
                    total_frames=40, noise=-0.1, progress_bar=False)
