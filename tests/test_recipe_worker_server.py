"""recipes/worker_server.py: the front door's forkserver starts only where local workers run,
preloaded, and its workers are born with SIGINT blocked (checked in a forked worker)."""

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
