"""What the workers' forkserver loads once, for every worker it forks
(``recipes/worker_server.py`` names this module last in its preload list): the recipe's own
module, and the compiled kernels a worker calls first.

- The recipe's module. A worker started by ``multiprocessing`` runs its parent's main
  script again (as ``__mp_main__``, so that objects pickled by reference to it resolve),
  unless the process it was forked from has it loaded already. ``"__main__"`` in a
  forkserver preload list should do that once in the server, but Python 3.11 (this project's)
  passes the server no script path for it, so it is done here: every worker of the recipe skipped
  ~0.6 CPU s of re-running the recipe's imports (Hydra's among them) on its way to its first
  window.
- numba. A process's first call of a numba kernel initialises numba's CPU target (its typing
  and lowering registries) before it loads the kernel from numba's on-disk cache: ~0.5 CPU s
  that every worker paid at its first env reset (the expert's planner). One step of a
  one-map grid env with its expert pays it here instead. The random generators of torch,
  NumPy and ``random`` are left as they were, so a worker draws what it drew before.

Both run while the learner runs its own imports. A failure in either leaves the worker to do
the work itself, as before (where a real error then shows, with its traceback).
"""

from __future__ import annotations

import os
import random

import numpy as np
import torch

#: The environment variable through which ``worker_server.start`` names the main script.
MAIN_PATH_ENV = "MEMNAV_RL_WORKER_MAIN"


def load_main(main_path: str | None) -> bool:
    """Run the main script ``main_path`` as ``__mp_main__`` (what each forked worker would
    otherwise do); ``False`` if there is none or it fails."""
    if not main_path:
        return False
    from multiprocessing import process, spawn

    process.current_process()._inheriting = True  # as the forkserver's own preload of __main__
    try:
        spawn.import_main_path(main_path)
    except Exception:  # each worker then runs it itself, and shows its error
        return False
    finally:
        del process.current_process()._inheriting
    return True


def warm_up() -> bool:
    """Reset and step a one-map ``GridNavEnv`` + ``AStarExpert`` (numba's start-up and the
    planner's kernels), the random generators untouched; ``False`` if it fails."""
    # the legacy global generator is what a worker's code may draw from: kept as it was
    state = random.getstate(), np.random.get_state()  # noqa: NPY002
    try:
        import utils  # recipes/utils.py: the grid env's builders

        from memnav_rl.envs import MapSpec

        with torch.random.fork_rng(devices=[]):
            env = utils._build_env([MapSpec("cul_de_sac", 2, 0)], 1, 5, "cycle", 0)
            td = env.reset()
            td["action"] = td["expert_action"]
            env.step(td)
            env.close()
    except Exception:  # a warm-up only: each worker then loads the kernels itself
        return False
    finally:
        random.setstate(state[0])
        np.random.set_state(state[1])  # noqa: NPY002
    return True


def _restore_pythonpath() -> None:
    """Take the recipes' folder that ``worker_server.start`` put first on ``PYTHONPATH`` out
    of this process's environment (``sys.path`` keeps it), so the workers' children do not
    inherit it."""
    parts = os.environ.get("PYTHONPATH", "").split(os.pathsep)
    if parts and parts[0] == os.path.dirname(os.path.abspath(__file__)):
        if parts[1:]:
            os.environ["PYTHONPATH"] = os.pathsep.join(parts[1:])
        else:
            os.environ.pop("PYTHONPATH", None)


_restore_pythonpath()
load_main(os.environ.pop(MAIN_PATH_ENV, None))  # the workers forked from here need it no more
warm_up()
