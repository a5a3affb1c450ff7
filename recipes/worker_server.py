"""The front door's worker processes, started early: a forkserver that imports what a
worker needs once, while the learner runs its own imports (``recipes/dagger_dnc.py``
calls :func:`start` before any heavy import).

This module imports the standard library only: once torch or torchrl is imported, the
multiprocessing start method is already set and the server would start too late to help.
"""

from __future__ import annotations

import os

# What a worker process imports before it can collect: with "forkserver" one server process
# imports these once, at the top of the recipe, while the learner runs its own imports,
# and each worker is then forked from it ready to go (with "spawn" every worker re-imports
# them all, ~5 s each on 2 shared cores, after the learner has set up). "worker_preload"
# last: the recipe's own module (which every worker otherwise runs again) and numba's
# kernels (recipes/worker_preload.py).
PRELOAD = ("torch", "torchrl.collectors", "memnav_rl.envs", "memnav_rl.experts",
           "memnav_rl.modules", "memnav_rl.trainers", "utils", "se2_utils", "worker_preload")
#: How the server learns the main script's path (``worker_preload.MAIN_PATH_ENV``).
MAIN_PATH_ENV = "MEMNAV_RL_WORKER_MAIN"
#: This folder: the preload list's recipe modules live here.
RECIPES = os.path.dirname(os.path.abspath(__file__))


def start(argv: list[str]) -> str | None:
    """Start the workers' forkserver now, unless the run has no local worker processes
    (``collector.mode=single``, a Ray or torch.distributed backend), the platform has no
    forkserver, a start method is already set, or ``MEMNAV_RL_START_METHOD`` names another
    one (e.g. ``spawn``). Returns the start method it set, or ``None``."""
    import multiprocessing as mp

    wanted = os.environ.get("MEMNAV_RL_START_METHOD", "forkserver")
    no_workers = any(a == "collector.mode=single"
                     or (a.startswith("collector.backend=") and a != "collector.backend=local")
                     for a in argv)
    if (no_workers or wanted not in mp.get_all_start_methods()
            or mp.get_start_method(allow_none=True) is not None):
        return None
    mp.set_start_method(wanted)
    if wanted == "forkserver":
        import signal
        from multiprocessing import forkserver, resource_tracker, spawn

        mp.set_forkserver_preload(list(PRELOAD))
        # Workers are forked from the server and inherit its signal mask: it starts with
        # SIGINT blocked, so a Ctrl-C reaches the learner only, as with spawned workers
        # (AsyncDAgger blocks it around their start). The resource tracker first: starting
        # it unblocks SIGINT in the caller.
        resource_tracker.ensure_running()
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        # Python 3.11 hands the server neither this process's sys.path nor its main
        # script, so the recipes' folder (utils, se2_utils, worker_preload) goes first on its
        # PYTHONPATH and the script's path, as each worker will compare it, in MAIN_PATH_ENV:
        # only the server's environment holds them (worker_preload takes them out again).
        main_path = spawn.get_preparation_data("server").get("init_main_from_path")
        saved = {key: os.environ.get(key) for key in ("PYTHONPATH", MAIN_PATH_ENV)}
        os.environ["PYTHONPATH"] = os.pathsep.join(
            p for p in (RECIPES, saved["PYTHONPATH"]) if p)
        os.environ.pop(MAIN_PATH_ENV, None)
        if main_path:
            os.environ[MAIN_PATH_ENV] = main_path
        try:
            forkserver.ensure_running()  # the server imports the preload list from here on
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            for key, value in saved.items():
                os.environ.pop(key, None)
                if value is not None:
                    os.environ[key] = value
    return wanted
