"""Executors: one function over a batch of items, on local processes or on a Ray cluster.

A batch job is ``task(state, item) -> result``, where ``state`` is what ``setup()`` builds once
per worker (the models: seconds to load, so never once per item). :meth:`Executor.imap` runs it
over the items and yields the results **in input order**, each as soon as it and every result
before it are done, to the one caller that uses them -- in GRIM the driver process, the only
writer of the memory store: workers compute and return, they never open the store for writing.
Input order makes a run's output independent of which worker finished first, so a local and a
Ray run of one batch write the same store.

* :class:`LocalExecutor` -- ``workers=1`` runs in this process; more start that many ``spawn``
  processes (``concurrent.futures``) sharing the cores (``OMP_NUM_THREADS`` and torch's thread
  count set to ``cores // workers`` in each).
* :class:`RayExecutor` -- ``workers`` Ray actors of ``cpus_per_worker`` CPUs each, each holding
  one ``state``; it uses the Ray already initialised in this process, else joins the cluster
  at ``address`` (``"auto"``, ``"host:6379"``, ``"ray://host:10001"``), else starts a local
  one. Ray is an optional extra (``pip install 'grim-studio[ray]'``), imported only when
  a :class:`RayExecutor` first runs, so ``import grim`` and the local executor never need it.

At most ``window`` items (default: twice the workers) are in flight or waiting to be handed
back, so a long batch never holds all of its inputs or results in memory. ``setup`` and
``task`` must be picklable (top-level functions, :func:`functools.partial` of them, frozen
dataclasses) for every executor but the in-process one. Close a partly consumed
:meth:`~Executor.imap` (``contextlib.closing``) to stop its workers at once.
"""

from __future__ import annotations

import os
import sys
from collections import deque
from collections.abc import Callable, Generator, Iterable
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from multiprocessing import get_context
from typing import Any, Literal, Protocol, TypeVar, get_args

from grim.errors import GrimError, InputError, ModelUnavailableError, PipelineError

__all__ = [
    "EXECUTORS",
    "Executor",
    "ExecutorName",
    "LocalExecutor",
    "RayExecutor",
    "WorkerLostError",
    "make_executor",
]

ExecutorName = Literal["local", "ray"]
EXECUTORS: tuple[str, ...] = get_args(ExecutorName)

S = TypeVar("S")
T = TypeVar("T")
R = TypeVar("R")


class WorkerLostError(PipelineError):
    """A worker process or Ray actor died (killed, out of memory) before returning a result."""


class Executor(Protocol):
    """Runs ``task(state, item)`` over items, ``state = setup()`` once per worker."""

    name: str
    workers: int

    def imap(
        self, setup: Callable[[], S], task: Callable[[S, T], R], items: Iterable[T]
    ) -> Generator[R, None, None]:
        """The results of ``task`` on ``items``, in input order (module docstring)."""
        ...


def _check_workers(workers: object, window: object) -> tuple[int, int]:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: must be a positive integer, got {workers!r}")
    if window is None:
        return workers, 2 * workers
    if isinstance(window, bool) or not isinstance(window, int) or window < workers:
        raise InputError(f"window: must be an integer >= workers ({workers}), got {window!r}")
    return workers, window


# ---- local processes -------------------------------------------------------------------------

# The state and task of a local worker process, set by its initializer. One per process by
# construction (concurrent.futures has no other place to keep per-worker state).
_LOCAL_WORKER: list[Any] = []


def _env_threads() -> int | None:
    raw = os.environ.get("OMP_NUM_THREADS", "").strip()
    return int(raw) if raw.isdigit() and int(raw) > 0 else None


def _set_threads(threads: int) -> None:
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(threads)


def _local_init(setup: Callable[[], Any], task: Callable[[Any, Any], Any], threads: int) -> None:
    _set_threads(threads)  # before setup imports torch, and again after it did
    state = setup()
    _set_threads(threads)
    _LOCAL_WORKER[:] = [state, task]


def _local_run(item: Any) -> Any:
    state, task = _LOCAL_WORKER
    return task(state, item)


class LocalExecutor:
    """This machine: in this process (``workers=1``) or ``workers`` spawned processes.

    Args:
        workers: worker processes; 1 runs every item here, in order.
        window: most items in flight or waiting to be handed back (default ``2 * workers``).
        threads_per_worker: torch/OpenMP threads of each worker process (default:
            ``OMP_NUM_THREADS`` where it is set, else the cores divided among the workers);
            ``workers=1`` leaves this process's setting alone.

    Featurization is bit-identical between workers running the same number of threads (so a
    local and a Ray run match exactly at one thread per worker); between thread counts the
    float32 sums run in another order and features differ in the last bits (~5e-7).
    """

    name = "local"

    def __init__(
        self, workers: int = 1, *, window: int | None = None, threads_per_worker: int | None = None
    ) -> None:
        self.workers, self.window = _check_workers(workers, window)
        self.threads_per_worker = (
            threads_per_worker or _env_threads() or max(1, (os.cpu_count() or 1) // self.workers)
        )

    def __repr__(self) -> str:
        return f"LocalExecutor(workers={self.workers})"

    def imap(
        self, setup: Callable[[], S], task: Callable[[S, T], R], items: Iterable[T]
    ) -> Generator[R, None, None]:
        if self.workers == 1:
            state = setup()
            for item in items:
                yield task(state, item)
            return
        pool = ProcessPoolExecutor(
            max_workers=self.workers,
            mp_context=get_context("spawn"),
            initializer=_local_init,
            initargs=(setup, task, self.threads_per_worker),
        )
        running: deque[Future[R]] = deque()
        source = iter(items)
        try:
            while True:
                for item in source:
                    running.append(pool.submit(_local_run, item))
                    if len(running) >= self.window:
                        break
                if not running:
                    return
                yield running.popleft().result()  # the oldest: results leave in input order
        except BrokenProcessPool as exc:
            raise WorkerLostError(f"a worker process died ({exc})") from exc
        finally:
            pool.shutdown(wait=True, cancel_futures=True)


# ---- Ray -------------------------------------------------------------------------------------


class _RayWorker:
    """One Ray actor: builds the state once, then runs the task on each item it is sent."""

    def __init__(self, setup: Callable[[], Any], task: Callable[[Any, Any], Any], cpus: int):
        _set_threads(cpus)
        self.state = setup()
        _set_threads(cpus)
        self.task = task

    def ready(self) -> bool:
        return True

    def run(self, item: Any) -> Any:
        return self.task(self.state, item)


def _import_ray() -> Any:
    try:
        import ray
    except ImportError as exc:
        raise ModelUnavailableError(
            "the ray executor needs Ray: pip install 'grim-studio[ray]' (or pip install ray), "
            "or use the local executor"
        ) from exc
    return ray


class RayExecutor:
    """A Ray cluster: ``workers`` actors, each with one state built by ``setup``.

    Args:
        workers: actors to start (each reserves ``cpus_per_worker`` CPUs of the cluster;
            actors that cannot be placed yet join when they start).
        address: the cluster to join (``ray.init(address=...)``); ``None``: a new local
            instance with ``max(cores, workers * cpus_per_worker)`` CPUs. A Ray already
            initialised in this process is used as it is, whatever ``address`` says.
        cpus_per_worker: CPUs (and torch threads) per actor.
        window: most items in flight or waiting to be handed back (default ``2 * workers``).

    A Ray started here is shut down by :meth:`close`; one that was joined or already running
    is left as it was. Every worker must import the same ``grim`` (installed on each node)
    and read the files the items name at the same paths (docs/architecture.md).
    """

    name = "ray"

    def __init__(
        self,
        workers: int = 1,
        *,
        address: str | None = None,
        cpus_per_worker: int = 1,
        window: int | None = None,
    ) -> None:
        self.workers, self.window = _check_workers(workers, window)
        if isinstance(cpus_per_worker, bool) or not isinstance(cpus_per_worker, int):
            raise InputError(f"cpus_per_worker: must be an integer, got {cpus_per_worker!r}")
        if cpus_per_worker < 1:
            raise InputError(f"cpus_per_worker: must be >= 1, got {cpus_per_worker}")
        if address is not None and (not isinstance(address, str) or not address.strip()):
            raise InputError("ray address: must be a non-empty string such as auto or host:6379")
        self.address = address
        self.cpus_per_worker = cpus_per_worker
        self._started_here = False

    def __repr__(self) -> str:
        return f"RayExecutor(workers={self.workers}, address={self.address!r})"

    def __enter__(self) -> RayExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _ray(self) -> Any:
        ray = _import_ray()
        if ray.is_initialized():
            return ray
        import logging

        kwargs: dict[str, Any] = {"logging_level": logging.WARNING, "include_dashboard": False}
        if self.address is None:
            cores = os.cpu_count() or 1
            kwargs["num_cpus"] = max(cores, self.workers * self.cpus_per_worker)
        try:
            ray.init(address=self.address, **kwargs)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            where = "a local Ray instance" if self.address is None else f"Ray at {self.address}"
            raise PipelineError(f"could not start or join {where}: {exc}") from exc
        self._started_here = True
        return ray

    def close(self) -> None:
        """Shut down the Ray instance this executor started (a joined one is left running)."""
        if self._started_here:
            import ray

            ray.shutdown()
            self._started_here = False

    def imap(
        self, setup: Callable[[], S], task: Callable[[S, T], R], items: Iterable[T]
    ) -> Generator[R, None, None]:
        ray = self._ray()
        actor_class = ray.remote(num_cpus=self.cpus_per_worker)(_RayWorker)
        actors = [
            actor_class.remote(setup, task, self.cpus_per_worker) for _ in range(self.workers)
        ]
        starting = {a.ready.remote(): a for a in actors}
        idle: deque[Any] = deque()
        running: dict[Any, tuple[int, Any]] = {}
        done: dict[int, Any] = {}
        source = enumerate(items)
        more, next_out = True, 0
        try:
            while True:
                while more and idle and len(running) + len(done) < self.window:
                    step = next(source, None)
                    if step is None:
                        more = False
                        break
                    actor = idle.popleft()
                    running[actor.run.remote(step[1])] = (step[0], actor)
                while next_out in done:
                    yield done.pop(next_out)
                    next_out += 1
                if not more and not running:
                    return
                ready, _ = ray.wait([*running, *starting], num_returns=1)
                for ref in ready:
                    if ref in starting:
                        actor = starting.pop(ref)
                        _ray_get(ray, ref)  # a failed setup (no model ...) raises here
                        idle.append(actor)
                    else:
                        index, actor = running.pop(ref)
                        done[index] = _ray_get(ray, ref)
                        idle.append(actor)
        finally:
            for actor in actors:
                ray.kill(actor)


def _ray_get(ray: Any, ref: Any) -> Any:
    """``ray.get(ref)``, with the worker's own GRIM error raised as it is (one clear line) and a
    dead actor as :class:`WorkerLostError`."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayActorError as exc:
        raise WorkerLostError(f"a Ray worker died ({type(exc).__name__})") from exc
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, GrimError):
            raise cause from None
        raise


def make_executor(
    name: str, *, workers: int = 1, address: str | None = None
) -> LocalExecutor | RayExecutor:
    """The executor ``name`` (one of :data:`EXECUTORS`) with ``workers`` workers; ``address``
    (a Ray cluster to join) is only for ``ray``."""
    if name == "local":
        if address is not None:
            raise InputError("a Ray address is only for the ray executor (--executor ray)")
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(workers, address=address)
    raise InputError(f"executor {name!r}: use one of {', '.join(EXECUTORS)}")
