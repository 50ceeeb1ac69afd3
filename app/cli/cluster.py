"""Run independent tasks in this process or on Dask distributed: the experiments' engine.

``--workers 1`` runs the tasks here, one after another, without importing Dask; ``--workers N``
starts a ``LocalCluster`` of N single-threaded worker processes (the default, N = the cores this
process may use); ``--scheduler tcp://HOST:8786`` uses a running cluster instead (its workers
need this softarm installed: they import the task function by name).

Each task is a picklable value that carries everything its result depends on (a trial: its rig,
target, seed and controller), and results come back in the order of the tasks, whatever the
order of completion, so the same tasks give the same results on any number of workers. A task
that raises is reported with its label and does not stop the others; Ctrl-C cancels what has
not finished and returns what has.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import sys
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Execution", "Failure", "Outcome", "add_arguments", "execution_from_args",
           "default_workers", "run_tasks"]


def default_workers() -> int:
    """The cores this process may run on (its affinity; the machine's count elsewhere)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class Execution:
    """Where tasks run: ``workers`` local processes (1: in this process) or a scheduler."""

    workers: int = 1
    scheduler: str | None = None
    # Threads instead of processes for a LocalCluster: cheap to start (tests of the Dask path
    # that need no process isolation). Never for results that must match across machines.
    threads: bool = False
    connect_timeout_s: float = 10.0

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {self.workers}")
        if self.scheduler is not None and not self.scheduler.startswith(("tcp://", "tls://",
                                                                          "inproc://")):
            raise ValueError(f"--scheduler must be an address like tcp://HOST:8786, "
                             f"got {self.scheduler!r}")

    @property
    def uses_dask(self) -> bool:
        return self.scheduler is not None or self.workers > 1


def add_arguments(p: argparse.ArgumentParser) -> None:
    """``--workers N`` | ``--scheduler ADDRESS`` on a subcommand."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None,
                   help=f"local Dask worker processes (default: the cores, {default_workers()}"
                   " here); 1 runs the trials in this process without Dask")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run the trials on an existing Dask cluster")


def execution_from_args(args: argparse.Namespace) -> Execution:
    workers = args.workers if args.workers is not None else default_workers()
    return Execution(workers=1 if args.scheduler else workers, scheduler=args.scheduler)


@dataclass
class Failure:
    """A task that raised: which one (its index and label) and what it raised."""

    index: int
    label: str
    error: str
    traceback: str = ""


@dataclass
class Outcome:
    """``results[i]`` is task i's result, or None when it failed or never ran."""

    results: list[Any]
    failures: list[Failure] = field(default_factory=list)
    interrupted: bool = False
    dashboard: str | None = None

    @property
    def finished(self) -> int:
        return sum(r is not None for r in self.results)


Progress = Callable[[int, int], None]


def _noop(_done: int, _total: int) -> None:
    pass


def _failure(index: int, label: str, exc: BaseException, tb: Any = None) -> Failure:
    lines = traceback.format_exception(type(exc), exc, tb if tb is not None
                                       else exc.__traceback__)
    return Failure(index, label, f"{type(exc).__name__}: {exc}", "".join(lines))


def run_tasks(fn: Callable[[Any], Any], tasks: Sequence[Any], execution: Execution,
              progress: Progress = _noop, label: Callable[[Any], str] = str,
              announce: Callable[[str], None] | None = None) -> Outcome:
    """``fn(task)`` for every task, in this process or on Dask; see the module docstring.

    ``fn`` must be a module-level function (workers import it by name). ``progress(done,
    total)`` is called as tasks finish; ``announce`` gets one line about the cluster (its
    dashboard) before the first task."""
    if not execution.uses_dask:
        return _run_here(fn, tasks, progress, label)
    return _run_on_dask(fn, tasks, execution, progress, label, announce or _stderr)


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def _run_here(fn, tasks, progress, label) -> Outcome:
    out = Outcome([None] * len(tasks))
    try:
        for i, task in enumerate(tasks):
            try:
                out.results[i] = fn(task)
            except Exception as exc:  # noqa: BLE001 - reported; the other tasks go on
                out.failures.append(_failure(i, label(task), exc))
            progress(i + 1, len(tasks))
    except KeyboardInterrupt:
        out.interrupted = True
    return out


@contextlib.contextmanager
def _client(execution: Execution):
    from distributed import Client, LocalCluster

    if execution.scheduler is not None:
        try:
            client = Client(execution.scheduler, timeout=execution.connect_timeout_s)
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"--scheduler {execution.scheduler}: no Dask scheduler answered "
                             f"within {execution.connect_timeout_s:g} s ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    # One thread per worker: the trials are CPU-bound Python, so threads would share a GIL.
    # Port 0: a free port, so several sweeps on one machine do not contend for 8787.
    cluster = LocalCluster(n_workers=execution.workers, threads_per_worker=1,
                           processes=not execution.threads, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    try:
        client = Client(cluster)
        try:
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


def _dashboard(client) -> str | None:
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # noqa: BLE001 - the address is a courtesy
        return None
    return client.dashboard_link if "dashboard" in services else None


def _run_on_dask(fn, tasks, execution, progress, label, announce) -> Outcome:
    try:
        from distributed import as_completed
    except ImportError:
        # `make run` installs what serving needs; Dask is the cluster extra (`make test` has it).
        raise ValueError("running trials on Dask needs the cluster extra: "
                         ".venv/bin/pip install -e '.[cluster]' (or --workers 1: in this "
                         "process, without Dask)") from None

    out = Outcome([None] * len(tasks))
    with _client(execution) as client:
        out.dashboard = _dashboard(client)
        where = execution.scheduler or (f"LocalCluster, {execution.workers} "
                                        f"{'threads' if execution.threads else 'processes'}")
        announce(f"dask: {len(tasks)} tasks on {where}; dashboard "
                 + (out.dashboard or "not served (install bokeh>=3.1 for it)"))
        # pure=False: two equal tasks (same seed twice) are still two trials.
        futures = client.map(fn, list(tasks), pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        done = 0
        try:
            for future in as_completed(futures):
                i = index[future.key]
                if future.status == "finished":
                    out.results[i] = future.result()
                else:
                    exc = future.exception()
                    out.failures.append(_failure(i, label(tasks[i]), exc, future.traceback()))
                future.release()
                done += 1
                progress(done, len(tasks))
        except KeyboardInterrupt:
            out.interrupted = True
            client.cancel([f for f in futures if not f.done()])
    out.failures.sort(key=lambda f: f.index)
    return out
