"""benchmarks/dagger_throughput.py's per-process CPU time (``--cpu``), read from /proc."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
import dagger_throughput

_BURN = """
import sys, time
start = time.process_time()
x = 0
while time.process_time() - start < 0.4:
    x += 1
print(time.process_time(), flush=True)
sys.stdin.readline()
"""


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_children_cpu_counts_a_live_child_and_its_own_cpu_time():
    before = dagger_throughput._children_cpu()
    child = subprocess.Popen(
        [sys.executable, "-c", _BURN], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        own = float(child.stdout.readline())  # the child's CPU seconds, by itself
        got = dagger_throughput._children_cpu() - before
    finally:
        child.communicate("\n", timeout=60)
    assert own >= 0.4
    # /proc counts in clock ticks (10 ms) and includes the interpreter's start-up: a wide
    # margin above, a tick below
    assert own - 0.02 <= got <= own + 1.0
    assert dagger_throughput._children_cpu() - before < 0.02  # an ended child is not counted


def test_paired_ratios_divide_within_each_repeat_and_take_the_median():
    frames = {"ff": [100.0, 200.0, 50.0], "dnc": [60.0, 80.0, 30.0], "lstm": [50.0, 50.0, 50.0]}
    got = dagger_throughput.paired_ratios(frames)
    assert set(got) == {"dnc", "lstm"}
    assert got["dnc"][0] == pytest.approx([0.6, 0.4, 0.6])
    assert got["dnc"][1] == pytest.approx(0.6)
    assert got["lstm"][1] == pytest.approx(0.5)  # median of 0.5, 0.25, 1.0
    # the ratio of the best runs (80 / 200 = 0.4) is not what this reports
    assert got["dnc"][1] != pytest.approx(max(frames["dnc"]) / max(frames["ff"]))


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_measure_in_turns_gives_every_arch_its_turns_of_whole_windows():
    # mode "single": no worker processes to pause, so this checks the bookkeeping: each
    # arch runs turns x per-turn updates of B x T frames, timed, with its learner's CPU
    got = dagger_throughput.measure_in_turns(
        ["ff", "lstm"], workers=1, envs=2, window=3, frames=36, warmup=1, turns=3, mode="single"
    )
    assert set(got) == {"ff", "lstm"}
    for figures in got.values():
        assert figures["frames_per_s"] > 0
        assert figures["learner_ms"] > 0
        assert figures["workers_ms"] == 0  # no worker process in mode "single"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc (Linux)")
def test_turns_from_the_command_line_run_that_many_turns_in_alternating_order(monkeypatch, capsys):
    # --turns 3 for ff and lstm, windows of 2 x 3 = 6 frames, 36 frames: per turn
    # round(36 / (3 * 6)) = 2 updates. By hand, the order of the updates: the warm-up
    # (1 each), then turn 0 ff ff lstm lstm, turn 1 reversed, turn 2 as turn 0.
    calls = []
    make = dagger_throughput._trainer

    def recording(arch, *args, **kwargs):
        trainer = make(arch, *args, **kwargs)
        update = trainer.update

        def counted(batch):
            calls.append(arch)
            return update(batch)

        trainer.update = counted
        return trainer

    monkeypatch.setattr(dagger_throughput, "_trainer", recording)
    monkeypatch.setattr(sys, "argv", [
        "dagger_throughput.py", "--arch", "ff", "lstm", "--turns", "3", "--workers", "1",
        "--envs", "2", "--window", "3", "--frames", "36", "--warmup", "1", "--mode", "single",
    ])
    threads = torch.get_num_threads()
    try:
        dagger_throughput.main()
    finally:
        torch.set_num_threads(threads)
    ff, lstm = ["ff"] * 2, ["lstm"] * 2
    assert calls == ["ff", "lstm", *ff, *lstm, *lstm, *ff, *ff, *lstm]
    out = capsys.readouterr().out
    assert "3 turns of about 12 frames per arch" in out
    assert len([line for line in out.splitlines() if line.startswith(("| ff |", "| lstm |"))]) == 4
