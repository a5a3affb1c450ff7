"""recipes/worker_preload.py: what the workers' forkserver loads once. Its warm-up loads the
expert's compiled kernels and leaves every random generator as it was; ``load_main`` runs
the main script once as ``__mp_main__``, the module a forked worker then finds loaded.
Each check runs in a fresh interpreter: the warm-up acts once per process."""

import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"


def _run(code: str, env: dict | None = None) -> list[str]:
    full = f"import sys; sys.path.insert(0, {str(RECIPES)!r})\n{code}"
    environ = {k: v for k, v in os.environ.items() if k != "MEMNAV_RL_WORKER_MAIN"}
    done = subprocess.run([sys.executable, "-c", full], capture_output=True, text=True,
                          timeout=300, check=False, cwd=ROOT, env={**environ, **(env or {})})
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.strip().splitlines()


_WARM = """
import random, numpy as np, torch
from memnav_rl.experts import planner
torch.manual_seed(7); np.random.seed(7); random.seed(7)
def compiled():
    return sorted(name for name in dir(planner)
                  if getattr(getattr(planner, name), "signatures", None))
before = compiled()
import worker_preload
after = compiled()
print(before == [], bool(after), "_observe_batch" in after)
# the draws after the warm-up are the draws of the seeds set before it
draws = (torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)])
torch.manual_seed(7); np.random.seed(7); random.seed(7)
again = (torch.rand(3).tolist(), np.random.rand(3).tolist(), [random.random() for _ in range(3)])
print(draws == again)
print(worker_preload.warm_up())
"""


def test_the_warm_up_loads_the_planners_kernels_and_draws_from_no_random_generator():
    lines = _run(_WARM)
    assert lines[-3] == "True True True"  # none compiled before; the batch kernel after
    assert lines[-2] == "True"
    assert lines[-1] == "True"  # it also reports success when called again


_MAIN = """
import os, sys
with open({log!r}, "a") as f:
    f.write(f"{{__name__}}\\n")
def answer():
    return 42
"""


def test_load_main_runs_the_script_once_as_mp_main_and_only_with_a_path(tmp_path):
    log, script = tmp_path / "runs.txt", tmp_path / "main.py"
    script.write_text(_MAIN.format(log=str(log)))
    lines = _run(
        "import os, sys, json, worker_preload\n"
        "print(json.dumps([worker_preload.load_main(None), worker_preload.load_main(''),\n"
        "                  os.environ.get('MEMNAV_RL_WORKER_MAIN'),\n"
        f"                  worker_preload.load_main({str(script)!r}),\n"
        "                  sys.modules['__main__'].__file__, sys.modules['__main__'].answer()]))",
        env={"MEMNAV_RL_WORKER_MAIN": str(script)},
    )
    # imported with the variable set: the script ran then, once, and the variable was taken
    # out of the environment; the explicit call finds it loaded (as a forked worker does)
    # and does not run it again
    assert json.loads(lines[-1]) == [False, False, None, True, str(script), 42]
    assert log.read_text().split() == ["__mp_main__"]


def test_the_recipes_folder_leaves_pythonpath_the_way_worker_server_put_it_there():
    other = str(ROOT / "benchmarks")
    lines = _run("import os, worker_preload; print(repr(os.environ.get('PYTHONPATH')))",
                 env={"PYTHONPATH": os.pathsep.join([str(RECIPES), other, str(ROOT)])})
    assert lines[-1] == repr(os.pathsep.join([other, str(ROOT)]))
    lines = _run("import os, worker_preload; print(repr(os.environ.get('PYTHONPATH')))",
                 env={"PYTHONPATH": os.pathsep.join([other, str(RECIPES)])})
    assert lines[-1] == repr(os.pathsep.join([other, str(RECIPES)]))  # not first: not ours
