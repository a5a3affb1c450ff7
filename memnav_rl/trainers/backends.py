"""Where the DAgger workers run: local processes, Ray actors or torch.distributed ranks.

:class:`~memnav_rl.trainers.AsyncDAgger` trains one learner process; its workers (groups of
Algorithm 1's learner threads, ``B`` environments each) are built by a *backend*:

* ``"local"`` (:class:`LocalBackend`, the default): worker processes on this machine,
  TorchRL's ``MultiAsyncCollector`` / ``MultiSyncCollector`` (or ``Collector`` in this
  process for ``mode="single"``). Weights go through shared memory
  (``SharedMemWeightSyncScheme``) and reach a worker between two of its steps.
* ``"ray"`` (:class:`RayBackend`): TorchRL's ``RayCollector``, one Ray actor per worker, on
  a local Ray instance or on a cluster (``address``). Weights go through TorchRL's
  ``RayWeightSyncScheme`` (a gloo process group between the learner and the actors).
* ``"distributed"`` (:class:`DistributedBackend`): TorchRL's ``DistributedCollector``, one
  torch.distributed rank per worker, started by the ``"mp"`` launcher (processes on this
  machine) or ``"submitit"`` (SLURM jobs). Weights go through TorchRL's
  ``DistributedWeightSyncScheme``.

On the two remote backends the learner's weights are sent after each update to the worker
whose window was just handed over, before it is released for its next ``[B, T]`` window
(``update_after_each_batch`` for Ray, ``update_interval=1`` for torch.distributed): a
worker that is collecting when an update lands gets it with its next window. Ray applies
them before the window starts (an actor runs one call at a time, so a window is acted by
one version); torch.distributed's receiver thread applies them as they arrive, possibly a
few steps into the window. The ``"policy_version"`` stamped on the frames and its lag
behind the learner are logged as on the local backend.

Faults: a worker that dies raises in the learner on every backend (the trainer turns it
into :class:`~memnav_rl.trainers.WorkerError` and saves ``last.pt``); none restarts a
worker, since a restarted one would have lost its environments and its weight-sync
connection: resume from ``last.pt`` instead, on any backend. ``shutdown`` stops every
worker process or actor (and the Ray instance a backend started itself).

>>> make_backend("local").name
'local'
>>> make_backend("mpi")
Traceback (most recent call last):
...
ValueError: backend must be one of ('local', 'ray', 'distributed'), got 'mpi'
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.collectors import Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import EnvBase

from memnav_rl._checks import _positive_int

__all__ = [
    "BACKENDS",
    "LAUNCHERS",
    "CollectorBackend",
    "DistributedBackend",
    "LocalBackend",
    "RayBackend",
    "make_backend",
    "require_ray",
]

BACKENDS = ("local", "ray", "distributed")
"""The accepted values of ``collector.backend``."""

LAUNCHERS = ("mp", "submitit", "submitit_delayed")
"""How :class:`DistributedBackend` starts its ranks (TorchRL's ``launcher`` values)."""

_RAY_HINT = "pip install memnav_rl[ray]"


def require_ray():
    """Import and return ``ray``; an ``ImportError`` naming the extra to install if absent."""
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"collector.backend='ray' needs the ray package, which is not installed: "
            f"{_RAY_HINT} (or pip install ray)"
        ) from err
    return ray


class _WorkerEnvMaker:
    """Picklable factory run in a remote worker: sets its torch threads and seeds its env.

    ``make_env()`` builds the env; with ``seed``, ``env.set_seed(seed)`` follows.
    """

    def __init__(
        self, make_env: Callable[[], EnvBase], seed: int | None, num_threads: int | None
    ) -> None:
        self.make_env = make_env
        self.seed = seed
        self.num_threads = num_threads

    def __call__(self) -> EnvBase:
        if self.num_threads is not None:
            torch.set_num_threads(self.num_threads)
        env = self.make_env()
        if self.seed is not None:
            env.set_seed(self.seed)
        return env


class CollectorBackend:
    """Builds the collector of :class:`~memnav_rl.trainers.AsyncDAgger`'s workers.

    Subclasses: :class:`LocalBackend`, :class:`RayBackend`, :class:`DistributedBackend`
    (:func:`make_backend` picks one by name). ``remote`` is ``True`` where the workers live
    outside this machine's process tree as seen by TorchRL's local collectors (their env
    factories must then be importable where the workers run).
    """

    name = "base"
    remote = False
    shares_tmp = True
    """Whether the workers write to this machine's temporary folder (then a failing
    worker's traceback is read back from there)."""

    def make_collector(
        self,
        make_env: Callable[[], EnvBase],
        policy: nn.Module,
        *,
        num_workers: int,
        mode: str,
        seed: int | None,
        num_threads: int | None,
        collector_kwargs: Mapping[str, Any],
    ):
        """The collector: ``num_workers`` workers each running ``make_env()`` with ``policy``.

        Args:
            make_env: picklable env factory of one worker (a batched env of ``B`` envs).
            policy: the acting policy (the workers' copy; not the learner's).
            num_workers: number of workers.
            mode: ``"async"`` (first-ready windows ``[B, T]``), ``"sync"`` (all workers'
                windows stacked, ``[W, B, T]``) or ``"single"`` (local backend only).
            seed: base seed of the workers' envs (``None``: unseeded).
            num_threads: torch threads per worker (``None``: the worker's default).
            collector_kwargs: TorchRL collector arguments (``frames_per_batch``,
                ``total_frames``, ``collector_class``, ...).
        """
        raise TypeError(f"{type(self).__name__} is abstract: use make_backend(name)")

    def push_weights(self, collector, weights: TensorDictBase) -> None:
        """Hand the learner's ``weights`` (``TensorDict.from_module(acting).data``) over."""
        collector.update_policy_weights_(weights)

    def shutdown(self, collector) -> None:
        """Stop the workers; never raises for a worker that already died."""
        collector.shutdown(raise_on_error=False)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class LocalBackend(CollectorBackend):
    """Worker processes on this machine (TorchRL's multi-process collectors): the default.

    ``mode="async"``: ``MultiAsyncCollector``; ``"sync"``: ``MultiSyncCollector`` (its
    ``frames_per_batch`` is the sum over workers); ``"single"``: ``Collector`` in the
    learner's process. Weights go through ``SharedMemWeightSyncScheme(sync=False)``: a
    non-blocking copy into a shared buffer each worker reads between its steps, so a dead
    worker cannot stall the learner.
    """

    name = "local"

    def make_collector(self, make_env, policy, *, num_workers, mode, seed, num_threads,
                       collector_kwargs):
        from torchrl.weight_update import SharedMemWeightSyncScheme

        common = dict(collector_kwargs)
        if mode == "single":
            collector = common.pop("collector_class", Collector)(make_env, policy, **common)
        else:
            cls = MultiAsyncCollector if mode == "async" else MultiSyncCollector
            if num_threads is not None:
                common.setdefault("num_threads", num_threads)
            common.setdefault(
                "weight_sync_schemes", {"policy": SharedMemWeightSyncScheme(sync=False)}
            )
            collector = cls([make_env] * num_workers, policy, **common)
        if seed is not None:
            collector.set_seed(seed)
        return collector


class _RemoteBackend(CollectorBackend):
    """Shared by Ray and torch.distributed: the weights are copied into the acting policy
    the collector holds in this process, and its weight-sync scheme sends them to the
    worker whose window was just handed over, before that worker collects again."""

    remote = True

    def __init__(self) -> None:
        self._acting: nn.Module | None = None

    @staticmethod
    def _check_mode(mode: str) -> bool:
        if mode not in ("async", "sync"):
            raise ValueError(
                f"mode must be 'async' or 'sync' on a remote backend, got {mode!r} "
                "('single' runs in this process: use backend='local')"
            )
        return mode == "sync"

    def push_weights(self, collector, weights: TensorDictBase) -> None:
        if self._acting is None:
            raise RuntimeError("push_weights() before make_collector()")
        TensorDict.from_module(self._acting).data.update_(weights)


class RayBackend(_RemoteBackend):
    """Workers as Ray actors (TorchRL's ``RayCollector`` and ``RayWeightSyncScheme``).

    Keyword Args:
        address: a running cluster's address (``"auto"``, ``"ray://head:10001"``,
            ``"head:6379"``), or ``None`` to start a local Ray instance (shut down again by
            :meth:`shutdown`). An instance this process already joined (``ray.init``
            called before) is used as it is and left running.
        num_cpus: CPUs of the local instance (``None``: all); ignored with ``address``.
        cpus_per_worker: CPUs each actor reserves (Ray's ``num_cpus``).
        gpus_per_worker: GPUs each actor reserves (Ray's ``num_gpus``; ``0``: none).
        runtime_env: Ray's ``runtime_env`` of the job. Default: ``PYTHONPATH`` set to this
            process's ``sys.path``, so the actors import the same modules (the recipe's
            ``utils`` included); on a cluster the same paths must exist on every node
            (a shared file system), else pass e.g. ``{"working_dir": "."}``.
        log_to_driver: show the actors' stdout/stderr here (their warnings; an actor's
            error reaches the learner as an exception either way).

    A worker that dies (its actor process killed, or its env raising) raises
    ``RayActorError`` / ``RayTaskError`` in the learner; it is not restarted.
    """

    name = "ray"
    shares_tmp = False  # an actor's error comes back with its traceback (RayTaskError)

    def __init__(
        self,
        *,
        address: str | None = None,
        num_cpus: int | None = None,
        cpus_per_worker: float = 1.0,
        gpus_per_worker: float = 0.0,
        runtime_env: Mapping[str, Any] | None = None,
        log_to_driver: bool = False,
    ) -> None:
        super().__init__()
        if address is not None and not (isinstance(address, str) and address):
            raise ValueError(f"address must be a non-empty str or None, got {address!r}")
        if num_cpus is not None:
            _positive_int("num_cpus", num_cpus)
        for name, value in (("cpus_per_worker", cpus_per_worker),
                            ("gpus_per_worker", gpus_per_worker)):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a number >= 0, got {value!r}")
        self.address = address
        self.num_cpus = num_cpus
        self.cpus_per_worker = float(cpus_per_worker)
        self.gpus_per_worker = float(gpus_per_worker)
        self.runtime_env = dict(runtime_env) if runtime_env is not None else None
        self.log_to_driver = bool(log_to_driver)
        self._owns_ray = False

    def _init_ray(self):
        ray = require_ray()
        if ray.is_initialized():
            return ray
        runtime_env = self.runtime_env
        if runtime_env is None:
            paths = [p for p in sys.path if p and os.path.isdir(p)]
            runtime_env = {"env_vars": {"PYTHONPATH": os.pathsep.join(paths)}}
        kwargs: dict[str, Any] = {
            "address": self.address,
            "include_dashboard": False,
            "log_to_driver": self.log_to_driver,
            "runtime_env": runtime_env,
            "configure_logging": True,
            "logging_level": "warning",
        }
        if self.address is None and self.num_cpus is not None:
            kwargs["num_cpus"] = self.num_cpus
        ray.init(**kwargs)
        self._owns_ray = True
        return ray

    def make_collector(self, make_env, policy, *, num_workers, mode, seed, num_threads,
                       collector_kwargs):
        from torchrl.collectors.distributed import RayCollector
        from torchrl.weight_update import RayWeightSyncScheme

        sync = self._check_mode(mode)
        ray = self._init_ray()
        try:
            need = num_workers * self.cpus_per_worker
            have = float(ray.cluster_resources().get("CPU", 0.0))
            if need > have:
                raise ValueError(
                    f"num_workers={num_workers} Ray actors of cpus_per_worker="
                    f"{self.cpus_per_worker:g} need {need:g} CPUs, but the Ray cluster has "
                    f"{have:g} (lower cpus_per_worker, or add nodes / num_cpus)"
                )
            kwargs = dict(collector_kwargs)
            frames_per_batch = kwargs.pop("frames_per_batch")
            total_frames = kwargs.pop("total_frames")
            collector_class = kwargs.pop("collector_class", Collector)
            exploration_type = kwargs.pop("exploration_type")
            remote = {"num_cpus": self.cpus_per_worker}
            if self.gpus_per_worker:
                remote["num_gpus"] = self.gpus_per_worker
            makers = [
                _WorkerEnvMaker(make_env, None if seed is None else seed + i, num_threads)
                for i in range(num_workers)
            ]
            collector = RayCollector(
                makers,
                policy,
                frames_per_batch=frames_per_batch,
                total_frames=total_frames,
                collector_class=collector_class,
                collector_kwargs=kwargs,
                exploration_type=exploration_type,
                sync=sync,
                remote_configs=remote,
                update_after_each_batch=True,
                weight_sync_schemes={"policy": RayWeightSyncScheme()},
            )
            self._acting = policy
            collector.update_policy_weights_()  # connect the weight sync; first weights
        except BaseException:
            self._shutdown_ray()
            raise
        return collector

    def shutdown(self, collector) -> None:
        try:
            collector.shutdown()
        except Exception:  # an actor that died: kill what is left below
            for actor in list(getattr(collector, "_remote_collectors", ())):
                with contextlib.suppress(Exception):
                    require_ray().kill(actor, no_restart=True)
        finally:
            self._acting = None
            self._shutdown_ray()

    def _shutdown_ray(self) -> None:
        if self._owns_ray:
            self._owns_ray = False
            ray = require_ray()
            if ray.is_initialized():
                ray.shutdown()

    def __repr__(self) -> str:
        return (f"RayBackend(address={self.address!r}, num_cpus={self.num_cpus}, "
                f"cpus_per_worker={self.cpus_per_worker:g})")


_NODE_KEY = re.compile(rb"^NODE_(\d+)_(status|out)$")


class _WatchedStore:
    """The learner's TCPStore of a DistributedCollector, with a worker's death noticed.

    TorchRL's learner polls ``NODE_<rank>_status`` in a tight loop and blocks on
    ``NODE_<rank>_out``: a rank that died would hang it. Here a read of either key waits
    while the key is absent and its rank is alive, raising once the rank is gone, and a
    poll that finds the rank not done yet sleeps a millisecond (no busy spin).
    """

    def __init__(self, store, alive: Callable[[int], str | None]) -> None:
        self._inner = store
        self._alive = alive

    def get(self, key):
        raw = key.encode() if isinstance(key, str) else key
        match = _NODE_KEY.match(raw)
        if match is None:
            return self._inner.get(key)
        rank = int(match.group(1))
        while not self._inner.check([key]):
            death = self._alive(rank)
            if death is not None:
                raise RuntimeError(death)
            time.sleep(0.002)
        value = self._inner.get(key)
        if match.group(2) == b"status" and value != b"done":
            death = self._alive(rank)
            if death is not None:
                raise RuntimeError(death)
            time.sleep(0.001)
        return value

    def __getattr__(self, name):
        return getattr(self._inner, name)


def _free_port() -> int:
    """A TCP port free now whose next two are free too (TorchRL uses port, +1, +2)."""
    for _ in range(50):
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port > 65000:
            continue
        try:
            for extra in (1, 2):
                with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
                    s.bind(("127.0.0.1", port + extra))
        except OSError:
            continue
        return port
    raise RuntimeError("no free TCP port found for torch.distributed")


def _distributed_collector_class():
    """TorchRL's DistributedCollector, watched for dead ranks, with a receive buffer laid
    out by the workers' own collector class (TorchRL's is a plain ``Collector``'s, which
    would not match a :class:`~memnav_rl.modules.WindowStateCollector`'s windows)."""
    from torchrl.collectors.distributed import DistributedCollector

    class _Watched(DistributedCollector):
        def _init_master_dist(self, world_size, backend):
            super()._init_master_dist(world_size, backend)
            self._store = _WatchedStore(self._store, self._rank_death)

        def _rank_death(self, rank: int) -> str | None:
            """``None`` while rank ``rank`` (1-based) runs, else how it ended."""
            jobs = getattr(self, "jobs", [])
            if not 1 <= rank <= len(jobs):
                return None
            job = jobs[rank - 1]
            if hasattr(job, "is_alive"):  # the mp launcher's process
                if job.is_alive():
                    return None
                return (f"distributed worker rank {rank} (pid {job.pid}) died with exit code "
                        f"{job.exitcode}")
            done = getattr(job, "done", None)  # a submitit job
            if callable(done) and done():
                return f"distributed worker rank {rank} (SLURM job {job.job_id}) ended: {job.state}"
            return None

        def _make_container(self):
            cls = self.collector_class
            if not (isinstance(cls, type) and issubclass(cls, Collector)) or cls is Collector:
                return super()._make_container()
            kwargs = dict(self.collector_kwargs[0], return_same_td=True)
            probe = cls(
                self.env_constructors[0],
                policy=self.policy,
                frames_per_batch=self._frames_per_batch_corrected,
                total_frames=-1,
                split_trajs=False,
                **kwargs,
            )
            try:
                first = next(iter(probe))
            finally:
                probe.shutdown()
            buffers = first.expand((self.num_workers, *first.shape)).clone().to_lazystack(0)
            if self._sync:
                buffers.lock_()
                self._tensordict_out = buffers
                self._tensordict_out_unbind = buffers.unbind(0)
                for td in self._tensordict_out_unbind:
                    td.lock_()
            else:
                self._tensordict_out = buffers.unbind(0)
                for td in self._tensordict_out:
                    td.lock_()

    return _Watched


class DistributedBackend(_RemoteBackend):
    """Workers as torch.distributed ranks (TorchRL's ``DistributedCollector`` and
    ``DistributedWeightSyncScheme``); the learner is rank 0.

    Keyword Args:
        launcher: ``"mp"`` (processes on this machine), ``"submitit"`` (one SLURM job per
            worker, from this process; needs ``pip install submitit``) or
            ``"submitit_delayed"`` (for clusters where a job cannot submit jobs).
        slurm_kwargs: ``submitit`` executor parameters (``timeout_min``, ``slurm_partition``,
            ``cpus_per_task``, ...), over TorchRL's ``DEFAULT_SLURM_CONF``.
        tcp_port: rank 0's port (it also uses the next two); ``None``: a free one (``mp``)
            or TorchRL's default ``10003`` (SLURM, where the nodes must agree on it).
        dist_backend: torch.distributed backend, ``"gloo"`` (CPU tensors) or ``"nccl"``.

    A rank that dies (its process killed, or its env raising) raises a ``RuntimeError``
    naming the rank and its exit code in the learner; it is not restarted. ``shutdown``
    stops the ranks, ends any left alive (``mp``) and destroys the process group.
    """

    name = "distributed"

    def __init__(
        self,
        *,
        launcher: str = "mp",
        slurm_kwargs: Mapping[str, Any] | None = None,
        tcp_port: int | None = None,
        dist_backend: str = "gloo",
    ) -> None:
        super().__init__()
        if launcher not in LAUNCHERS:
            raise ValueError(f"launcher must be one of {LAUNCHERS}, got {launcher!r}")
        if tcp_port is not None and not (isinstance(tcp_port, int) and 0 < tcp_port < 65534):
            raise ValueError(f"tcp_port must be an int in 1..65533 or None, got {tcp_port!r}")
        if dist_backend not in ("gloo", "nccl", "mpi", "ucc"):
            raise ValueError(
                f"dist_backend must be one of ('gloo', 'nccl', 'mpi', 'ucc'), got {dist_backend!r}"
            )
        self.launcher = launcher
        self.shares_tmp = launcher == "mp"
        self.slurm_kwargs = dict(slurm_kwargs) if slurm_kwargs is not None else None
        self.tcp_port = tcp_port
        self.dist_backend = dist_backend

    def make_collector(self, make_env, policy, *, num_workers, mode, seed, num_threads,
                       collector_kwargs):
        from torchrl.weight_update import DistributedWeightSyncScheme

        sync = self._check_mode(mode)
        if self.launcher.startswith("submitit"):
            try:
                import submitit  # noqa: F401
            except ImportError as err:
                raise ImportError(
                    f"launcher={self.launcher!r} needs the submitit package: "
                    "pip install memnav_rl[slurm] (or pip install submitit)"
                ) from err
        if torch.distributed.is_initialized():
            raise RuntimeError(
                "backend='distributed' makes this process rank 0 of a new process group, "
                "but torch.distributed is already initialized here"
            )
        kwargs = dict(collector_kwargs)
        frames_per_batch = kwargs.pop("frames_per_batch")
        total_frames = kwargs.pop("total_frames")
        collector_class = kwargs.pop("collector_class", Collector)
        exploration_type = kwargs.pop("exploration_type")
        makers = [
            _WorkerEnvMaker(make_env, None if seed is None else seed + i, num_threads)
            for i in range(num_workers)
        ]
        port = self.tcp_port
        if port is None and self.launcher == "mp":
            port = _free_port()
        cls = _distributed_collector_class()
        extra = {} if self.slurm_kwargs is None else {"slurm_kwargs": self.slurm_kwargs}
        collector = cls(
            makers,
            policy,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            collector_class=collector_class,
            collector_kwargs=kwargs,
            exploration_type=exploration_type,
            sync=sync,
            launcher=self.launcher,
            tcp_port=port,
            backend=self.dist_backend,
            update_interval=1,
            weight_sync_schemes={
                "policy": DistributedWeightSyncScheme(backend=self.dist_backend, sync=sync)
            },
            **extra,
        )
        self._acting = policy
        return collector

    def shutdown(self, collector) -> None:
        jobs = list(getattr(collector, "jobs", []))
        try:
            collector.shutdown()
        except Exception:  # a rank that died: end the others below
            pass
        finally:
            self._acting = None
            for job in jobs:
                if hasattr(job, "is_alive"):
                    job.join(timeout=5)
                    if job.is_alive():
                        job.terminate()
                        job.join(timeout=5)
                    if job.is_alive():
                        job.kill()
                        job.join()
                elif hasattr(job, "cancel") and not job.done():
                    with contextlib.suppress(Exception):
                        job.cancel()
            for scheme in (getattr(collector, "_weight_sync_schemes", None) or {}).values():
                with contextlib.suppress(Exception):
                    scheme.shutdown()
            if torch.distributed.is_initialized():
                with contextlib.suppress(Exception):
                    torch.distributed.destroy_process_group()

    def __repr__(self) -> str:
        return f"DistributedBackend(launcher={self.launcher!r}, tcp_port={self.tcp_port})"


def make_backend(backend: str | CollectorBackend = "local", **options: Any) -> CollectorBackend:
    """The backend named ``backend`` (one of :data:`BACKENDS`), built with ``options``.

    ``options`` are the keyword arguments of :class:`RayBackend` or
    :class:`DistributedBackend` (none for ``"local"``); a ``CollectorBackend`` instance is
    returned as it is (then ``options`` must be empty).

    Raises:
        ValueError: an unknown name (naming the accepted ones), or options of another
            backend.
        ImportError: ``"ray"`` where ray is not installed (naming ``memnav_rl[ray]``).
    """
    if isinstance(backend, CollectorBackend):
        if options:
            raise ValueError(f"options {sorted(options)} given with a backend instance {backend!r}")
        return backend
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    cls = {"local": LocalBackend, "ray": RayBackend, "distributed": DistributedBackend}[backend]
    if backend == "ray":
        require_ray()
    try:
        return cls(**options)
    except TypeError as err:
        raise ValueError(f"backend={backend!r} does not take the options {sorted(options)}: {err}") from err
