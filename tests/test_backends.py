"""Tests for memnav_rl.trainers.backends: AsyncDAgger on Ray actors and torch.distributed ranks.

Each end-to-end test starts from a checkpoint of a short run on the local backend and
resumes it on the remote one (2 CPU workers, the expert driving), so one start of the
workers checks: the resumed weights and update counter reach the workers (the first
windows are stamped with the checkpoint's version), the version advances with the
updates, the loss falls, the windows carry only the window-start recurrent state, and
nothing is left running after shutdown. The Ray tests skip, saying why, only where ray
cannot be imported (``make test`` installs it: ``pip install -e .[ray]``).
"""

import functools
import os
import signal
import statistics
import sys
import tempfile
from pathlib import Path

import pytest
import torch
from reference import fail_after
from torchrl.envs import TransformedEnv

from memnav_rl.envs import GridNavEnv, map_set
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import WINDOW_STATE_KEY, make_policy
from memnav_rl.trainers import (
    BACKENDS,
    AsyncDAgger,
    DistributedBackend,
    RayBackend,
    WorkerError,
    load_checkpoint,
    make_backend,
)
from memnav_rl.trainers.backends import _WatchedStore, _WorkerEnvMaker

try:
    import ray
except ImportError as err:  # only here are the Ray tests skipped
    ray, _RAY_MISSING = None, f"ray cannot be imported ({err}): pip install memnav_rl[ray]"
else:
    _RAY_MISSING = ""

needs_ray = pytest.mark.skipif(ray is None, reason=_RAY_MISSING or "ray is importable")
TRAIN = map_set("train")
B, T = 8, 5


def _env(batch_size: int = B):
    env = GridNavEnv(TRAIN, batch_size=[batch_size], max_steps=60, seed=0)
    return TransformedEnv(env, AStarExpert())


def _failing_env():
    env = _env()
    env.append_transform(fail_after(12, "env broke on purpose in a remote worker"))
    return env


def _descendants(pid: int | None = None) -> list[str]:
    """Command lines of the live processes below ``pid`` (this process), from /proc;
    Python's own resource tracker (started once per interpreter, not by a backend) is
    left out."""
    pid = os.getpid() if pid is None else pid
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if fields[0] != "Z":
            children.setdefault(int(fields[1]), []).append(int(entry.name))
    found, todo = [], list(children.get(pid, []))
    while todo:
        child = todo.pop()
        todo.extend(children.get(child, []))
        try:
            cmd = (Path("/proc") / str(child) / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        text = cmd.decode(errors="replace").strip()
        if "resource_tracker" not in text:
            found.append(text)
    return found


def _trainer(policy, total, *, tmp_path, backend="local", mode="single", env_fn=None, **kw):
    return AsyncDAgger(
        policy,
        env_fn or functools.partial(_env, B),
        num_workers=2,
        frames_per_batch=B * T,
        total_frames=total,
        mode=mode,
        backend=backend,
        optimizer=torch.optim.Adam(policy.parameters(), lr=3e-3),
        beta=1.0,  # the expert drives: one fixed data distribution, so the loss must fall
        checkpoint_dir=tmp_path / "checkpoints",
        config={"model": dict(policy.config)},
        progress_bar=False,
        seed=3,
        **kw,
    )


def _lstm():
    torch.manual_seed(0)
    return make_policy("lstm", hidden=32)


def _local_checkpoint(tmp_path, updates: int = 4) -> Path:
    """``last.pt`` after ``updates`` updates on the local backend (this process)."""
    first = _trainer(_lstm(), updates * B * T, tmp_path=tmp_path)
    first.train()
    assert first.counters["updates"] == updates
    return tmp_path / "checkpoints" / "last.pt"


def _resume_and_train(tmp_path, backend, options, updates=40):
    """Resume the local checkpoint on ``backend``; return (trainer, batches' metadata)."""
    last = _local_checkpoint(tmp_path)
    saved = load_checkpoint(last)
    start = saved["counters"]["updates"]
    policy = _lstm()
    trainer = _trainer(policy, (start + updates) * B * T, tmp_path=tmp_path,
                       backend=backend, backend_options=options, mode="async")
    trainer.resume(last)
    for key, value in saved["model"].items():
        torch.testing.assert_close(policy.state_dict()[key], value)
    seen = []
    with trainer:
        for batch in trainer.collect():
            seen.append({
                "keys": set(batch.keys(True, True)),
                "versions": batch["policy_version"].unique().tolist(),
            })
            metrics = trainer.update(batch)
            trainer.push_weights()
            trainer.log(metrics)
        trainer.shutdown()
    return trainer, seen, start


def _check_resumed_run(trainer, seen, start, updates=40):
    hist = trainer.history
    assert trainer.counters["updates"] == start + updates
    assert [h["updates"] for h in hist] == list(range(start + 1, start + updates + 1))
    # the resumed weights and version reached the workers: the first window is stamped
    # with the checkpoint's update counter, and none with an older one (the first two
    # windows may come from one worker, the second then acted by the first update)
    assert seen[0]["versions"] == [start]
    assert min(min(s["versions"]) for s in seen) == start
    # the weights pushed after each update reach the workers: the stamped version rises
    # with the learner's counter and trails it by about one window per other worker
    versions = [h["policy_version"] for h in hist]
    assert max(versions[-5:]) >= start + updates - 4
    assert statistics.mean(versions[:6]) < statistics.mean(versions[15:21]) < statistics.mean(versions[-6:])
    assert statistics.median(h["policy_lag"] for h in hist[4:]) <= 2
    # with the expert driving, the loss falls (an LSTM starts near 5 ln 4 = 6.93 per window)
    # (in this process, mode="single", the ratio was 0.73..0.80 over seeds 0..2)
    loss0 = statistics.mean(h["loss_objective"] for h in hist[:10])
    loss1 = statistics.mean(h["loss_objective"] for h in hist[-10:])
    assert loss1 < 0.9 * loss0, (loss0, loss1)
    # only the window-start recurrent state travels (WindowStateCollector on the workers)
    for s in seen:
        assert (WINDOW_STATE_KEY, "packed") in s["keys"]
        assert "recurrent_state_h" not in s["keys"]
        assert ("next", "recurrent_state_h") not in s["keys"]


# ------------------------------------------------------------------ choosing a backend
def test_make_backend_names_the_accepted_values_and_refuses_foreign_options():
    assert BACKENDS == ("local", "ray", "distributed")
    assert make_backend("local").name == "local"
    with pytest.raises(ValueError, match=r"backend must be one of \('local', 'ray', "
                                         r"'distributed'\), got 'slurm'"):
        make_backend("slurm")
    with pytest.raises(ValueError, match=r"backend='local' does not take the options \['address'\]"):
        make_backend("local", address="auto")
    with pytest.raises(ValueError, match="launcher must be one of"):
        make_backend("distributed", launcher="torchrun")
    with pytest.raises(ValueError, match="tcp_port must be an int"):
        DistributedBackend(tcp_port=70000)
    with pytest.raises(ValueError, match=r"mode='single' runs in this process, so it needs "
                                         r"backend='local', got backend='distributed'"):
        AsyncDAgger(_lstm(), _env, frames_per_batch=20, total_frames=20, mode="single",
                    backend="distributed")
    with pytest.raises(ValueError, match="backend must be one of"):
        AsyncDAgger(_lstm(), _env, frames_per_batch=20, total_frames=20, backend="threads")


def test_a_missing_ray_names_the_extra_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    with pytest.raises(ImportError, match=r"pip install memnav_rl\[ray\]"):
        make_backend("ray")
    with pytest.raises(ImportError, match=r"pip install memnav_rl\[ray\]"):
        AsyncDAgger(_lstm(), _env, frames_per_batch=20, total_frames=20, backend="ray")


def test_a_missing_submitit_names_the_package(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "submitit", None)
    trainer = AsyncDAgger(_lstm(), _env, frames_per_batch=20, total_frames=20,
                          backend="distributed", backend_options={"launcher": "submitit"},
                          progress_bar=False)
    with pytest.raises(ImportError, match=r"pip install memnav_rl\[slurm\]"):
        trainer.start()
    assert trainer.collector is None and _descendants() == []
    # the workers' traceback folder made before the collector went away with it
    assert list(Path(tempfile.gettempdir()).glob(f"memnav_dagger_{os.getpid()}_*")) == []


@needs_ray
def test_ray_options_are_checked():
    with pytest.raises(ValueError, match="cpus_per_worker must be a number >= 0, got -1"):
        RayBackend(cpus_per_worker=-1)
    with pytest.raises(ValueError, match="num_cpus must be a positive int, got 0"):
        RayBackend(num_cpus=0)
    with pytest.raises(ValueError, match="address must be a non-empty str or None"):
        RayBackend(address="")


def test_worker_env_maker_seeds_each_worker_apart():
    a = _WorkerEnvMaker(functools.partial(_env, B), seed=5, num_threads=None)()
    b = _WorkerEnvMaker(functools.partial(_env, B), seed=5, num_threads=None)()
    c = _WorkerEnvMaker(functools.partial(_env, B), seed=6, num_threads=None)()
    ra, rb, rc = a.reset(), b.reset(), c.reset()
    torch.testing.assert_close(ra["position"], rb["position"])
    assert not torch.equal(torch.cat([ra["position"], ra["goal"]]),
                           torch.cat([rc["position"], rc["goal"]]))


class _FakeStore:
    def __init__(self, values):
        self.values, self.polls = dict(values), 0

    def check(self, keys):
        self.polls += 1
        return all(k in self.values for k in keys)

    def get(self, key):
        return self.values[key]

    def set(self, key, value):
        self.values[key] = value


def test_watched_store_raises_for_a_dead_rank_instead_of_waiting():
    alive = {1: None, 2: "distributed worker rank 2 (pid 7) died with exit code -9"}
    store = _WatchedStore(_FakeStore({"NODE_1_status": b"done", "TRAINER_status": b"alive"}),
                          alive.get)
    assert store.get("NODE_1_status") == b"done"
    assert store.get("TRAINER_status") == b"alive"  # other keys pass through
    store.set("NODE_1_out", b"updated")  # other methods reach the real store
    assert store.get("NODE_1_out") == b"updated"
    with pytest.raises(RuntimeError, match=r"rank 2 \(pid 7\) died with exit code -9"):
        store.get("NODE_2_out")  # absent key, dead rank: raises instead of blocking
    store._inner.values["NODE_2_status"] = b"busy"
    with pytest.raises(RuntimeError, match="rank 2"):
        store.get("NODE_2_status")  # present but never done, and its rank is gone


# ------------------------------------------------------------------ Ray
@needs_ray
@pytest.mark.slow
def test_ray_resumes_a_local_checkpoint_trains_and_leaves_nothing(tmp_path):
    trainer, seen, start = _resume_and_train(tmp_path, "ray", {"num_cpus": 2})
    _check_resumed_run(trainer, seen, start)
    assert trainer.collector is None
    assert not ray.is_initialized()  # the local instance it started is shut down
    assert _descendants() == []


@needs_ray
@pytest.mark.slow
def test_ray_a_killed_actor_raises_worker_error_and_no_actor_is_left(tmp_path):
    ray.init(num_cpus=2, include_dashboard=False, logging_level="warning",
             runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}})
    try:
        trainer = _trainer(_lstm(), 400 * B * T, tmp_path=tmp_path, backend="ray", mode="async")
        with pytest.raises(WorkerError, match="a DAgger worker failed") as info:
            with trainer:
                for batch in trainer.collect():
                    trainer.log(trainer.update(batch))
                    trainer.push_weights()
                    if trainer.counters["updates"] == 3:
                        ray.kill(trainer.collector.remote_collectors[0])
        assert "Actor" in str(info.value) or "actor" in str(info.value)
        assert trainer.stop_reason == "worker"
        assert load_checkpoint(trainer.stop_checkpoint)["counters"]["updates"] >= 3
        assert trainer.collector is None
        from ray._private import state

        # the instance was started by the test, so it stays up; no actor of the run is alive
        alive = [a for a in state.actors().values() if a["State"] != "DEAD"]
        assert alive == [], alive
        # a worker whose env raises: its own traceback comes back
        failing = _trainer(_lstm(), 400 * B * T, tmp_path=tmp_path / "f", backend="ray",
                           mode="async", env_fn=_failing_env)
        with pytest.raises(WorkerError, match="env broke on purpose in a remote worker"):
            failing.train()
        assert [a for a in state.actors().values() if a["State"] != "DEAD"] == []
    finally:
        ray.shutdown()
    assert _descendants() == []


# ------------------------------------------------------------------ torch.distributed
@pytest.mark.slow
def test_distributed_mp_resumes_a_local_checkpoint_trains_and_leaves_nothing(tmp_path):
    trainer, seen, start = _resume_and_train(tmp_path, "distributed", {"launcher": "mp"})
    _check_resumed_run(trainer, seen, start)
    assert trainer.collector is None
    assert not torch.distributed.is_initialized()
    assert _descendants() == []


@pytest.mark.slow
def test_distributed_a_killed_rank_raises_worker_error_naming_it_and_nothing_is_left(tmp_path):
    trainer = _trainer(_lstm(), 400 * B * T, tmp_path=tmp_path, backend="distributed",
                       mode="async")
    with pytest.raises(WorkerError, match=r"distributed worker rank 1 \(pid \d+\) died with "
                                          r"exit code -9"):
        with trainer:
            for batch in trainer.collect():
                trainer.log(trainer.update(batch))
                trainer.push_weights()
                if trainer.counters["updates"] == 3:
                    os.kill(trainer.collector.jobs[0].pid, signal.SIGKILL)
    assert trainer.stop_reason == "worker"
    assert load_checkpoint(trainer.stop_checkpoint)["counters"]["updates"] >= 3
    assert trainer.collector is None and not torch.distributed.is_initialized()
    assert _descendants() == []
    # a rank whose env raises: the learner shows the rank's own traceback
    failing = _trainer(_lstm(), 400 * B * T, tmp_path=tmp_path / "f", backend="distributed",
                       mode="async", env_fn=_failing_env)
    with pytest.raises(WorkerError, match="env broke on purpose in a remote worker"):
        failing.train()
    assert _descendants() == []


# ------------------------------------------------------------------ the recipe
RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "dagger_dnc.py"


def _recipe(tmp_path, *overrides, name="run"):
    import subprocess

    cmd = [
        sys.executable, str(RECIPE), "model.arch=lstm", "model.hidden=16",
        "collector.total_frames=400", "env.envs_per_worker=4", "env.val_stride=40",
        "logger.progress_bar=false", "logger.backend=", f"logger.log_dir={tmp_path}",
        f"logger.exp_name={name}", "eval.enabled=false",
        f"hydra.run.dir={tmp_path / ('hydra_' + name)}", *overrides,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False)


def test_the_recipe_refuses_an_unknown_backend_in_one_line(tmp_path):
    out = _recipe(tmp_path, "collector.backend=mpi")
    assert out.returncode == 2, out.stderr[-2000:]
    assert out.stderr.strip().splitlines() == [
        "dagger_dnc.py: error: collector.backend: backend must be one of "
        "('local', 'ray', 'distributed'), got 'mpi'"
    ]


@needs_ray
@pytest.mark.slow
def test_the_recipe_trains_on_ray_with_collector_backend_ray(tmp_path):
    # the actors import the recipe's own utils module (its folder reaches them on PYTHONPATH)
    out = _recipe(tmp_path, "collector.backend=ray", "collector.ray.num_cpus=2")
    assert out.returncode == 0, out.stderr[-3000:]
    saved = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert saved["counters"]["frames"] == 400 and saved["counters"]["updates"] == 20
    assert saved["config"]["collector"]["backend"] == "ray"
    assert _descendants() == []
