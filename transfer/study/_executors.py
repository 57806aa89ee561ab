"""Executors: where work units run.

An executor takes a picklable top-level function and its arguments and returns a
:class:`concurrent.futures.Future`; the engine waits on futures the same way whatever runs them.

- :class:`ProcessExecutor` (the default): a local process pool (``spawn`` start method, so workers never
  inherit a forked torch/OpenMP state).
- :class:`RayExecutor`: Ray tasks on a local Ray instance or, with ``address``, a cluster (``pip install
  "swimgait[ray]"``). On a cluster the results directory must be on a filesystem every node sees.
- :class:`SerialExecutor`: one unit at a time in a thread of the calling process (debugging).

Every worker runs with ``threads_per_worker`` torch threads (default 1), which is also what makes the
same seeds give the same numbers on any executor.
"""

from __future__ import annotations

import abc
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from typing import Any

from sim.errors import ConfigError
from transfer._ray import init_ray


def _exit_with_parent(parent: int, seconds: float = 1.0) -> None:
    """Watch the process that started this worker; when it is gone (the engine was killed), exit, so that
    no worker outlives its study (a killed study resumes from its files)."""
    while True:
        time.sleep(seconds)
        if os.getppid() != parent:
            os._exit(1)


def watch_parent(parent: int) -> None:
    """Start a daemon thread that ends this process once process ``parent`` (the pid that started it) is
    gone: a process-pool initializer."""
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True, name="parent-watch").start()


def init_worker(threads: int, parent: int | None = None) -> None:
    """Set up a worker process: ``threads`` torch / BLAS threads; with ``parent`` (the pid that started
    it), a watchdog that ends the worker when that process is gone (:func:`watch_parent`)."""
    if parent is not None:
        watch_parent(parent)
    os.environ["OMP_NUM_THREADS"] = str(threads)
    os.environ["MKL_NUM_THREADS"] = str(threads)
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import torch
    except ImportError:  # pragma: no cover - torch is a dependency
        return
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)


def _call_in_worker(threads: int, fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    init_worker(threads)
    return fn(*args)


def probe(value: float) -> dict[str, Any]:
    """A trivial unit for checking an executor: echoes ``value`` with the worker's pid and torch threads."""
    import torch

    return {"value": value, "square": value * value, "pid": os.getpid(), "threads": torch.get_num_threads()}


class Executor(abc.ABC):
    """Runs functions somewhere and hands back futures.

    Args:
        workers: how many functions run at once.
        threads_per_worker: torch threads in each worker.
    """

    name = "executor"

    def __init__(self, workers: int, threads_per_worker: int = 1) -> None:
        if workers <= 0:
            raise ConfigError(f"workers must be positive (got {workers})")
        self.workers = workers
        self.threads_per_worker = threads_per_worker

    @abc.abstractmethod
    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        """Run ``fn(*args)``; ``fn`` must be a picklable top-level function."""

    @abc.abstractmethod
    def shutdown(self, cancel: bool = False) -> None:
        """Release the workers; with ``cancel``, drop queued work and do not wait for running work."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown(cancel=exc[0] is not None)


class SerialExecutor(Executor):
    """One function at a time, in a background thread of this process."""

    name = "serial"

    def __init__(self, workers: int = 1, threads_per_worker: int = 1) -> None:
        super().__init__(1, threads_per_worker)
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="swimgait-unit")

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._pool.submit(_call_in_worker, self.threads_per_worker, fn, args)

    def shutdown(self, cancel: bool = False) -> None:
        self._pool.shutdown(wait=not cancel, cancel_futures=cancel)


class ProcessExecutor(Executor):
    """A local pool of ``workers`` processes (``spawn``)."""

    name = "process"

    def __init__(self, workers: int = 2, threads_per_worker: int = 1) -> None:
        super().__init__(workers, threads_per_worker)
        self._pool = ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=init_worker,
            initargs=(threads_per_worker, os.getpid()),
        )

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._pool.submit(fn, *args)

    def shutdown(self, cancel: bool = False) -> None:
        if cancel:
            # Do not wait for running units: terminate the workers (their units resume from checkpoints).
            procs = list(getattr(self._pool, "_processes", {}).values())
            self._pool.shutdown(wait=False, cancel_futures=True)
            for proc in procs:
                if proc.is_alive():
                    proc.terminate()
            for proc in procs:
                proc.join(timeout=5)
        else:
            self._pool.shutdown(wait=True)


class RayExecutor(Executor):
    """Ray tasks, one CPU each, at most ``workers`` at once.

    Args:
        workers: concurrent tasks (a local Ray gets this many CPUs).
        threads_per_worker: torch threads in each task.
        address: a Ray cluster address (``"ray://host:10001"`` or ``"auto"``); ``None`` starts a local Ray.
    """

    name = "ray"

    def __init__(self, workers: int = 2, threads_per_worker: int = 1, address: str | None = None) -> None:
        super().__init__(workers, threads_per_worker)
        try:
            import ray
        except ImportError:
            raise ConfigError(
                "the ray executor needs Ray: pip install 'swimgait[ray]' (or use --executor process)"
            ) from None
        self._ray = ray
        self._owns = not ray.is_initialized()
        if self._owns:
            init_ray(ray, address, workers)
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_call_in_worker)

    def submit(self, fn: Callable[..., Any], *args: Any) -> Future:
        return self._remote.remote(self.threads_per_worker, fn, args).future()

    def shutdown(self, cancel: bool = False) -> None:
        if self._owns and self._ray.is_initialized():
            self._ray.shutdown()


def check_executor(kind: str, address: str | None = None) -> None:
    """Raise what :func:`make_executor` would raise for these settings, without starting anything.

    Raises:
        ConfigError: an unknown kind, ``address`` without Ray, or Ray not installed.
    """
    if kind not in ("process", "ray", "serial"):
        raise ConfigError(f"unknown executor {kind!r}; valid executors: process, ray, serial")
    if address is not None and kind != "ray":
        raise ConfigError(f"--address is a Ray cluster address; it needs --executor ray (got {kind!r})")
    if kind == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError(
                "the ray executor needs Ray: pip install 'swimgait[ray]' (or use --executor process)"
            )


def make_executor(
    kind: str, workers: int, threads_per_worker: int = 1, address: str | None = None
) -> Executor:
    """Build an executor by name (``process``, ``ray``, ``serial``).

    Raises:
        ConfigError: an unknown kind, or ``address`` given for a non-Ray executor.
    """
    check_executor(kind, address)
    if kind == "process":
        return ProcessExecutor(workers, threads_per_worker)
    if kind == "ray":
        return RayExecutor(workers, threads_per_worker, address)
    if kind == "serial":
        return SerialExecutor(workers, threads_per_worker)
    raise ConfigError(f"unknown executor {kind!r}; valid executors: process, ray, serial")
