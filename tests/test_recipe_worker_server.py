"""recipes/worker_server.py: the front door's forkserver starts only where local workers run,
preloaded, and its workers are born with SIGINT blocked (checked in a forked worker)."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


_SERVER_SCRIPT = """
import multiprocessing as mp, signal, sys
sys.path.insert(0, {recipes!r})
import worker_server

def report(queue):
    queue.put((sorted(s.name for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])),
               'memnav_rl.trainers' in sys.modules))

if __name__ == '__main__':
    print(worker_server.start({argv!r}))
    if mp.get_start_method() == 'forkserver':
        queue = mp.Queue()
        worker = mp.Process(target=report, args=(queue,))
        worker.start()
        print(queue.get(timeout=60))
        worker.join()
    print(sorted(s.name for s in signal.pthread_sigmask(signal.SIG_BLOCK, [])))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="the forkserver start is for Linux")
@pytest.mark.parametrize("argv, env, started", [
    ([], {}, "forkserver"),
    (["collector.mode=single"], {}, "None"),
    (["collector.backend=ray"], {}, "None"),
    ([], {"MEMNAV_RL_START_METHOD": "spawn"}, "spawn"),
])
def test_the_workers_server_starts_preloaded_with_sigint_blocked_only_where_workers_run(
        tmp_path, argv, env, started):
    script = tmp_path / "server.py"
    script.write_text(_SERVER_SCRIPT.format(recipes=str(RECIPES), argv=argv))
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=180,
                          check=False, env={**os.environ, **env})
    assert done.returncode == 0, done.stderr[-3000:]
    lines = done.stdout.split("\n")
    assert lines[0] == started
    if started == "forkserver":
        # a worker forked from the server: SIGINT blocked, the package already imported
        assert lines[1] == "(['SIGINT'], True)"
    assert lines[-2] == "[]"  # the recipe's own mask is back as it was


_RUNS_SCRIPT = """
import json, multiprocessing as mp, os, sys
sys.path.insert(0, {recipes!r})
with open({log!r}, "a") as f:  # every run of this script's top level, by process id
    f.write(f"{{os.getpid()}}\\n")
import worker_server

def report(queue):
    queue.put((os.getpid(), "utils" in sys.modules, "numba" in sys.modules,
               os.environ.get("PYTHONPATH"), os.environ.get("MEMNAV_RL_WORKER_MAIN")))

if __name__ == "__main__":
    before = (os.environ.get("PYTHONPATH"), os.environ.get("MEMNAV_RL_WORKER_MAIN"))
    worker_server.start([])
    after = (os.environ.get("PYTHONPATH"), os.environ.get("MEMNAV_RL_WORKER_MAIN"))
    queue = mp.Queue()
    workers = [mp.Process(target=report, args=(queue,)) for _ in range(2)]
    for w in workers:
        w.start()
    reports = [queue.get(timeout=120) for _ in workers]
    for w in workers:
        w.join()
    print(json.dumps({{"main": os.getpid(), "env": [before, after], "workers": reports}}))
"""


@pytest.mark.skipif(sys.platform != "linux", reason="the forkserver start is for Linux")
def test_the_server_runs_the_main_script_once_so_its_workers_do_not(tmp_path):
    log, script = tmp_path / "runs.txt", tmp_path / "runs.py"
    script.write_text(_RUNS_SCRIPT.format(recipes=str(RECIPES), log=str(log)))
    env = {k: v for k, v in os.environ.items() if k not in ("MEMNAV_RL_START_METHOD",
                                                             "MEMNAV_RL_WORKER_MAIN")}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=300, check=False, env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout.strip().splitlines()[-1])
    runs = [int(pid) for pid in log.read_text().split()]
    workers = [w[0] for w in out["workers"]]
    # the script ran in this process and once in the server, never in a worker
    assert len(runs) == 2 and runs[0] == out["main"] and not set(runs) & set(workers)
    for _, has_utils, has_numba, pythonpath, main_env in out["workers"]:
        # the recipes' modules preloaded (the server found the recipes' folder, though
        # the script runs from elsewhere), and the environment the recipe had
        assert has_utils and has_numba
        assert pythonpath == env.get("PYTHONPATH") and main_env is None
    assert out["env"][0] == out["env"][1] == [env.get("PYTHONPATH"), None]
