"""Faults in training: stop signals, a failed worker, unwritable outputs, resumed logs.

The trainer-level tests run in this process (``mode="single"``); the recipe-level tests
start ``recipes/dagger_dnc.py`` in its own session, wait for its first updates by polling
its CSV log (generous timeouts, no fixed sleep as the only synchronisation), then send the
signal or kill a worker, and check what it leaves behind.
"""

import functools
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest
import torch
from reference import fail_after
from torchrl.envs import TransformedEnv
from torchrl.record.loggers.csv import CSVLogger

from memnav_rl.envs import GridNavEnv, map_set
from memnav_rl.experts import AStarExpert
from memnav_rl.modules import make_policy
from memnav_rl.trainers import (
    AsyncDAgger,
    TrainingInterrupted,
    WorkerError,
    load_checkpoint,
    save_checkpoint,
)

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "dagger_dnc.py"
TRAIN = map_set("train")


def _env(batch_size: int = 4):
    env = GridNavEnv(TRAIN, batch_size=[batch_size], max_steps=50, seed=0)
    return TransformedEnv(env, AStarExpert())


def _failing_env():
    env = _env(4)
    env.append_transform(fail_after(12, "env broke on purpose"))  # windows of 5 steps: two updates, then it breaks
    return env


def _trainer(tmp_path, total=200, env_fn=None, optimizer_cls=torch.optim.RMSprop, **kw):
    torch.manual_seed(0)
    policy = make_policy("ff", hidden=16)
    return AsyncDAgger(
        policy,
        env_fn or functools.partial(_env, 4),
        mode="single",
        frames_per_batch=20,
        total_frames=total,
        optimizer=optimizer_cls(policy.parameters(), lr=1e-3),
        checkpoint_dir=tmp_path / "checkpoints",
        config={"model": dict(policy.config)},
        progress_bar=False,
        **kw,
    )


class _Escaped(Exception):
    """Raised by the test's own SIGINT handler: the signal reached code outside the trainer."""


def _escape(signum, frame):
    raise _Escaped(signal.Signals(signum).name)


# ----------------------------------------------------------------------- trainer level
def test_a_failed_worker_saves_the_last_completed_update():
    with tempfile.TemporaryDirectory() as tmp:
        trainer = _trainer(Path(tmp), total=2000, env_fn=_failing_env)
        with pytest.raises(WorkerError, match="env broke on purpose"):
            trainer.train()
        assert trainer.stop_reason == "worker"
        assert trainer.stop_checkpoint == Path(tmp) / "checkpoints" / "last.pt"
        saved = load_checkpoint(trainer.stop_checkpoint)
        assert saved["counters"]["updates"] == trainer.counters["updates"] == 2
        assert saved["counters"]["frames"] == 40
        for key, value in trainer.policy.state_dict().items():
            torch.testing.assert_close(saved["model"][key], value)
        assert trainer.collector is None


class _SignallingRMSprop(torch.optim.RMSprop):
    """Sends a signal to this process in the middle of its second step."""

    signum = signal.SIGINT

    def step(self, closure=None):
        self.calls = getattr(self, "calls", 0) + 1
        if self.calls == 2:
            os.kill(os.getpid(), self.signum)
            time.sleep(0.05)  # the handler has run by now; the step goes on
        return super().step(closure)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_during_an_update_stops_after_it_and_saves_it(tmp_path, signum):
    previous = {s: signal.signal(s, _escape) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        _SignallingRMSprop.signum = signum
        trainer = _trainer(tmp_path, total=2000, optimizer_cls=_SignallingRMSprop)
        with pytest.raises(TrainingInterrupted) as info:
            trainer.train()
        assert info.value.signum == signum
        assert trainer.stop_reason == signal.Signals(signum).name
        # the interrupted update was completed, counted and saved with its weights
        assert trainer.counters["updates"] == 2 and trainer.counters["frames"] == 40
        saved = load_checkpoint(tmp_path / "checkpoints" / "last.pt")
        assert saved["counters"]["updates"] == 2
        for key, value in trainer.policy.state_dict().items():
            torch.testing.assert_close(saved["model"][key], value)
        steps = {float(s["step"]) for s in saved["optimizer"]["state"].values()}
        assert steps == {2.0}
        # the handlers that were there before are back
        assert signal.getsignal(signal.SIGINT) is _escape
        assert signal.getsignal(signal.SIGTERM) is _escape
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def test_stale_temporary_files_and_folders_are_removed(tmp_path):
    ckpt_dir = tmp_path / "checkpoints"
    ckpt_dir.mkdir()
    stale = ckpt_dir / "last.pt.abc123.tmp"
    stale.write_bytes(b"half a checkpoint")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    dead_pid = int(dead.stdout)
    orphan = Path(tempfile.gettempdir()) / f"memnav_dagger_{dead_pid}_x1"
    orphan.mkdir(exist_ok=True)
    trainer = _trainer(tmp_path, total=40)
    trainer.train()
    assert not stale.exists() and not orphan.exists()
    assert (ckpt_dir / "last.pt").is_file()
    assert list(ckpt_dir.glob("*.tmp")) == []
    assert list(Path(tempfile.gettempdir()).glob(f"memnav_dagger_{os.getpid()}_*")) == []


def test_an_unwritable_checkpoint_dir_is_refused_before_any_work(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    trainer = _trainer(tmp_path, total=2000)
    trainer.checkpoint_dir = blocker / "checkpoints"
    with pytest.raises(ValueError, match=r"checkpoint_dir '.*a_file/checkpoints' is not a writable folder"):
        trainer.train()
    assert trainer.counters["frames"] == 0 and trainer.collector is None


def _rows(path: Path) -> list[tuple[int, float]]:
    return [(int(s), float(v)) for s, v in (line.split(",") for line in path.read_text().split())]


def test_resume_neither_repeats_nor_keeps_abandoned_csv_rows(tmp_path):
    def run(total, resume=None):
        logger = CSVLogger(exp_name="logs", log_dir=str(tmp_path))
        validator = lambda policy: {"success": 0.5, "accuracy": 0.25}  # noqa: E731
        trainer = _trainer(tmp_path, total=total, logger=logger, log_every=1,
                           validator=validator, validate_every=100)
        if resume is not None:
            trainer.resume(resume)
        trainer.train()
        return trainer

    scalars = tmp_path / "logs" / "scalars"
    run(200)  # checkpoints at 100 and 200 (the final validation)
    snapshot = tmp_path / "at200.pt"
    snapshot.write_bytes((tmp_path / "checkpoints" / "last.pt").read_bytes())
    run(300, resume=snapshot)  # logs up to 300 ...
    loss_before = _rows(scalars / "train" / "loss_objective.csv")
    run(300, resume=snapshot)  # ... then that run is lost and resumed again from 200
    run(300, resume=tmp_path / "checkpoints" / "last.pt")  # a finished run: nothing to train
    for path in scalars.rglob("*.csv"):
        steps = [s for s, _ in _rows(path)]
        assert steps == sorted(set(steps)), (path.name, steps)
    loss = _rows(scalars / "train" / "loss_objective.csv")
    assert [s for s, _ in loss] == list(range(20, 301, 20))
    assert loss[:10] == loss_before[:10]  # rows up to the checkpoint are kept as they were
    assert [s for s, _ in _rows(scalars / "val" / "success.csv")] == [100, 200, 300]


# ----------------------------------------------------------------------- recipe level
def _session_processes(sid: int) -> list[int]:
    """Processes still alive in session ``sid`` (the recipe's, started with a new session)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _children(pid: int) -> list[tuple[int, str]]:
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append((int(entry.name), cmd))
    return out


def _workers(pid: int) -> list[int]:
    """The collector workers of the recipe ``pid``: spawned children, or the children of
    its forkserver (the recipe's default start on Linux, ``recipes/worker_server.py``)."""
    out = []
    for child, cmd in _children(pid):
        if "spawn_main" in cmd:
            out.append(child)
        elif "forkserver" in cmd:
            out += [grandchild for grandchild, _ in _children(child)]
    return out


def _blocks_sigint(pid: int) -> bool:
    """Whether the main thread of process ``pid`` has ``SIGINT`` in its signal mask."""
    for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
        if line.startswith("SigBlk:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGINT - 1) & 1)
    raise AssertionError(f"no SigBlk line for process {pid}")


@pytest.fixture
def start(tmp_path):
    """``start(*overrides)`` starts the recipe in its own session (see :func:`_start`);
    whatever the test's outcome, every process of the sessions it started is killed."""
    procs = []

    def _go(*overrides: str) -> subprocess.Popen:
        procs.append(_start(tmp_path, *overrides))
        return procs[-1]

    yield _go
    for proc in procs:
        for pid in _session_processes(proc.pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


def _start(tmp_path: Path, *overrides: str) -> subprocess.Popen:
    cmd = [
        sys.executable, str(RECIPE),
        "collector.total_frames=1000000",
        "env.envs_per_worker=4",
        "env.val_stride=20",
        "logger.validate_every=1000000",
        "logger.progress_bar=false",
        "logger.log_every=1",
        f"logger.log_dir={tmp_path}",
        "logger.exp_name=run",
        "eval.enabled=false",
        f"hydra.run.dir={tmp_path / 'hydra'}",
        *overrides,
    ]
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=ROOT)


def _wait_for_updates(proc: subprocess.Popen, tmp_path: Path, updates: int, timeout: float = 300):
    log = tmp_path / "run" / "logs" / "scalars" / "train" / "loss_objective.csv"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if log.is_file() and len(log.read_text().split()) >= updates:
            return
        if proc.poll() is not None:
            pytest.fail(f"the recipe ended early ({proc.returncode}): {proc.stderr.read()[-3000:]}")
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    pytest.fail(f"no {updates} updates logged within {timeout} s")


def _finish(proc: subprocess.Popen, timeout: float = 180) -> tuple[str, str]:
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        _, err = proc.communicate()
        pytest.fail(f"the recipe did not stop within {timeout} s: {err[-3000:]}")


def _check_stopped(proc, out, err, tmp_path, code, updates):
    assert proc.returncode == code, err[-3000:]
    assert "Traceback" not in err and "SystemError" not in err, err[-5000:]
    assert "leaked" not in err, err  # no semaphore left for the resource tracker
    lines = [line for line in err.splitlines() if "resume with:" in line]
    assert len(lines) == 1, err
    command = shlex.split(lines[0].split("resume with:", 1)[1])
    assert command[:2] == ["python", str(RECIPE)]
    assert command[-1].startswith("+resume=")
    last = Path(command[-1].split("=", 1)[1])
    assert last == tmp_path / "run" / "checkpoints" / "last.pt"
    saved = load_checkpoint(last)
    assert saved["counters"]["updates"] >= updates
    assert saved["counters"]["frames"] == 20 * saved["counters"]["updates"]  # 4 envs x 5 steps
    assert list((tmp_path / "run" / "checkpoints").glob("*.tmp")) == []
    assert list(Path(tempfile.gettempdir()).glob(f"memnav_dagger_{proc.pid}_*")) == []
    deadline = time.monotonic() + 30
    while _session_processes(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert _session_processes(proc.pid) == []  # no worker left behind
    return command, saved


@pytest.mark.slow
def test_ctrl_c_of_the_process_group_saves_quietly_and_prints_the_resume_command(tmp_path, start):
    # the DNC: its compiled memory step used to spill ~200 lines of SystemError per worker
    proc = start("model.arch=dnc_reg", "model.hidden=32")
    _wait_for_updates(proc, tmp_path, 2)
    # the workers block SIGINT: none can raise KeyboardInterrupt, so the ending below does
    # not depend on where each worker happens to be (it used to fail by chance)
    workers = _workers(proc.pid)
    assert len(workers) == 2, _children(proc.pid)
    assert [_blocks_sigint(pid) for pid in workers] == [True, True]
    assert not _blocks_sigint(proc.pid)  # the learner handles it
    os.killpg(proc.pid, signal.SIGINT)
    out, err = _finish(proc)
    _check_stopped(proc, out, err, tmp_path, 130, 2)
    assert len(err.strip().splitlines()) == 1, err  # that one line is all


@pytest.mark.slow
def test_sigterm_saves_and_the_printed_command_resumes_without_repeating_log_rows(tmp_path, start):
    proc = start("model.arch=ff")
    _wait_for_updates(proc, tmp_path, 3)
    os.kill(proc.pid, signal.SIGTERM)
    out, err = _finish(proc)
    command, saved = _check_stopped(proc, out, err, tmp_path, 143, 3)
    frames = int(saved["counters"]["frames"])
    target = frames + 3 * 20
    command = [sys.executable] + [
        f"collector.total_frames={target}" if c.startswith("collector.total_frames=") else c
        for c in command[1:]
    ]
    done = subprocess.run([*command, f"hydra.run.dir={tmp_path / 'hydra2'}"], capture_output=True,
                          text=True, timeout=300, cwd=ROOT, check=False)
    assert done.returncode == 0, done.stderr[-3000:]
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["counters"]["frames"] == target
    for path in (tmp_path / "run" / "logs" / "scalars").rglob("*.csv"):
        steps = [s for s, _ in _rows(path)]
        assert steps == sorted(set(steps)), (path.name, steps)
    loss_steps = [s for s, _ in _rows(tmp_path / "run" / "logs" / "scalars" / "train" / "loss_objective.csv")]
    assert loss_steps[-3:] == [frames + 20, frames + 40, frames + 60]


@pytest.mark.slow
def test_a_killed_worker_saves_and_prints_the_resume_command(tmp_path, start):
    proc = start("model.arch=ff")
    _wait_for_updates(proc, tmp_path, 2)
    workers = _workers(proc.pid)
    assert len(workers) == 2, _children(proc.pid)
    os.kill(workers[0], signal.SIGKILL)
    out, err = _finish(proc)
    _check_stopped(proc, out, err, tmp_path, 1, 2)
    assert re.search(r"a DAgger worker failed", err), err


def _adam_checkpoint(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    policy = make_policy("ff", hidden=128)
    adam = torch.optim.Adam(policy.parameters(), lr=1e-3)
    return save_checkpoint(tmp_path / "adam.pt", policy, adam, {"model": dict(policy.config)},
                           {"frames": 0, "updates": 0})


def _run(tmp_path: Path, *overrides: str, timeout: float = 300) -> subprocess.CompletedProcess:
    cmd = [
        sys.executable, str(RECIPE), "model.arch=ff", "collector.mode=single",
        "env.envs_per_worker=4", "env.val_stride=20", "logger.progress_bar=false",
        f"logger.log_dir={tmp_path}", "logger.exp_name=run", "eval.enabled=false",
        f"hydra.run.dir={tmp_path / 'hydra'}", *overrides,
    ]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, cwd=ROOT, check=False)


@pytest.mark.slow
def test_resume_refuses_another_optimizer_and_applies_a_new_lr(tmp_path):
    ckpt = _adam_checkpoint(tmp_path)
    refused = _run(tmp_path, "optim.name=rmsprop", "collector.total_frames=40", f"+resume={ckpt}")
    assert refused.returncode == 2, refused.stderr[-3000:]
    assert "Traceback" not in refused.stderr
    assert refused.stderr.strip().count("\n") == 0, refused.stderr
    assert "optimizer Adam, but the optimizer given is RMSprop" in refused.stderr
    # a constant rate (the default decays it over the budget), so last.pt keeps the rate applied
    applied = _run(tmp_path, "optim.name=adam", "optim.lr=0.0005", "optim.decay=null",
                   "collector.total_frames=40", f"+resume={ckpt}")
    assert applied.returncode == 0, applied.stderr[-3000:]
    assert "resume: optimizer lr = 0.0005 applied (the checkpoint had 0.001)" in applied.stdout
    last = load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")
    assert last["optimizer"]["param_groups"][0]["lr"] == 0.0005


@pytest.mark.slow
def test_resume_says_which_l2_settings_apply_when_they_differ_from_the_checkpoints(tmp_path):
    # a run saved under the earlier default (lambda 1e-3 under the sum) resumed with today's
    torch.manual_seed(0)
    policy = make_policy("dnc_reg", hidden=32)  # an arch with an L2 group
    adam = torch.optim.Adam(policy.parameters(), lr=1e-3)
    old = {"l2_lambda": 0.001, "l2_norm": "sum", "l2_group": "auto"}
    ckpt = save_checkpoint(tmp_path / "old.pt", policy, adam, {"model": dict(policy.config), "loss": old},
                           {"frames": 0, "updates": 0})
    ff_policy = make_policy("ff", hidden=128)  # no group: its L2 settings are not mentioned
    ff = save_checkpoint(tmp_path / "ff.pt", ff_policy, torch.optim.Adam(ff_policy.parameters(), lr=1e-3),
                         {"model": dict(ff_policy.config), "loss": old}, {"frames": 0, "updates": 0})
    quiet = _run(tmp_path, "optim.name=adam", "collector.total_frames=40", f"+resume={ff}")
    assert quiet.returncode == 0 and "resume: loss." not in quiet.stdout, quiet.stderr[-3000:]
    dnc = ("model.arch=dnc_reg", "model.hidden=32", "logger.exp_name=dnc")
    moved = _run(tmp_path, "optim.name=adam", "collector.total_frames=40", *dnc, f"+resume={ckpt}")
    assert moved.returncode == 0, moved.stderr[-3000:]
    assert ("resume: loss.l2_lambda = 10.0 applied (the checkpoint had 0.001; pass "
            "loss.l2_lambda=0.001 to keep it)") in moved.stdout
    assert "resume: loss.l2_norm = 'mean' applied (the checkpoint had 'sum'" in moved.stdout
    assert "loss.l2_group" not in moved.stdout  # unchanged: not mentioned
    kept = _run(tmp_path, "optim.name=adam", "collector.total_frames=80", "loss.l2_lambda=0.001",
                "loss.l2_norm=sum", *dnc, f"+resume={ckpt}")
    assert kept.returncode == 0, kept.stderr[-3000:]
    assert "resume: loss." not in kept.stdout


@pytest.mark.slow
def test_an_unwritable_log_dir_is_refused_before_training(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    started = time.monotonic()
    done = _run(tmp_path, "logger.backend=", f"logger.log_dir={blocker / 'runs'}",
                "collector.total_frames=100000", "logger.validate_every=50000")
    assert done.returncode == 2, done.stderr[-3000:]
    assert "Traceback" not in done.stderr
    assert re.fullmatch(r"dagger_dnc\.py: error: logger\.log_dir '.*a_file/runs/run/checkpoints' is "
                        r"not a writable folder \(.*\); choose another one\n", done.stderr), done.stderr
    assert time.monotonic() - started < 120  # no training happened (it takes minutes)
