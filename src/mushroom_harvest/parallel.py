"""Embarrassingly parallel work (one task per scene, bed or seed): in this process, in local
processes, or on a Ray cluster, with the same results whichever runs it.

``run_tasks(fn, jobs, workers=W, ray=R)`` calls ``fn(*job)`` for every job and yields
``(index, result)`` as the tasks finish (in any order; callers that write files or aggregate
do so by index, so the order never changes a result). ``fn`` must be a module-level function
(it is pickled to the workers) and its results picklable.

- ``ray=None``, ``workers <= 1``: one after the other in this process.
- ``ray=None``, ``workers > 1``: a pool of ``workers`` fresh (spawned) processes on this machine.
- ``ray="auto"``: Ray. Connects to the cluster this machine already belongs to (``ray start``
  or ``RAY_ADDRESS``), and when there is none starts a private one on this machine with
  ``workers`` CPUs, shut down again at the end. ``ray="local"`` always starts the private one.
  (Ray's ``auto`` finds any Ray instance running on this machine, including another command's
  private one, whose end would end this run's tasks too: use ``local`` beside such a run.)
- ``ray=ADDRESS`` (``host:6379`` or ``ray://host:10001``): that cluster. Every node needs this
  package installed in the same version (``pip install`` it there, as on this machine); tasks
  send their results back to the driver, which writes every file, so a cluster run writes the
  same files as a local run.

Ray's usage statistics are switched off (``RAY_USAGE_STATS_ENABLED=0``) and its dashboard UI
is not asked for (``include_dashboard=False``; Ray still runs its own head and agent processes,
on 127.0.0.1 for a private cluster): nothing is sent anywhere. Where Ray is already
initialised (a test's local cluster, a notebook), ``run_tasks`` uses it and leaves it running.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from .config import ConfigError

RAY_CHOICES = ("auto", "local")


def check_ray(value: str | None) -> str | None:
    """``None``, ``auto``, ``local`` or a cluster address; anything else is one line."""
    if value is None or value in RAY_CHOICES:
        return value
    if value.startswith("ray://") or (":" in value and value.rsplit(":", 1)[1].isdigit()):
        return value
    raise ConfigError(f"--ray = {value!r}: must be auto, local or a cluster address (host:port or ray://host:port)")


def _quiet_ray_env() -> None:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_DISABLE_DOCKER_CPU_WARNING", "1")


def _import_ray() -> Any:
    _quiet_ray_env()
    try:
        import ray
    except ImportError as exc:   # pragma: no cover - ray is a dependency
        raise ConfigError(f"--ray needs the ray package ({exc}); install it with the set-up") from exc
    return ray


@contextlib.contextmanager
def ray_cluster(address: str, num_cpus: int | None = None) -> Iterator[Any]:
    """Ray, initialised for the block (see the module docstring); yields the ``ray`` module."""
    ray = _import_ray()
    if ray.is_initialized():
        yield ray
        return
    opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": True, "configure_logging": False}
    try:
        if address == "local":
            ray.init(num_cpus=num_cpus, **opts)
        elif address == "auto":
            try:
                ray.init(address="auto", **opts)
            except ConnectionError:
                ray.init(num_cpus=num_cpus, **opts)
        else:
            ray.init(address=address, **opts)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise ConfigError(f"--ray {address}: cannot connect to a Ray cluster ({str(exc).splitlines()[0]})") from exc
    try:
        yield ray
    finally:
        ray.shutdown()


def _indexed(args: tuple[Callable[..., Any], int, tuple[Any, ...]]) -> tuple[int, Any]:
    fn, i, job = args
    return i, fn(*job)


def run_tasks(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], *, workers: int = 1,
              ray: str | None = None) -> Iterator[tuple[int, Any]]:
    """``fn(*job)`` for every job, yielding ``(index, result)`` as each finishes."""
    ray = check_ray(ray)
    if not jobs:
        return
    if ray is not None:
        yield from _run_ray(fn, jobs, ray, max(1, workers))
    elif workers <= 1:
        for i, job in enumerate(jobs):
            yield i, fn(*job)
    else:
        with mp.get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            yield from pool.imap_unordered(_indexed, [(fn, i, job) for i, job in enumerate(jobs)])


def _run_ray(fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], address: str,
             workers: int) -> Iterator[tuple[int, Any]]:
    with ray_cluster(address, num_cpus=workers) as ray:
        remote = ray.remote(num_cpus=1, max_retries=1)(fn)
        refs = {remote.remote(*job): i for i, job in enumerate(jobs)}
        pending = list(refs)
        try:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    try:
                        result = ray.get(ref)
                    except ray.exceptions.RayTaskError as exc:   # the task's own error, not Ray's wrapper
                        cause = getattr(exc, "cause", None)
                        if isinstance(cause, Exception):
                            raise cause from None
                        raise
                    yield refs[ref], result
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
