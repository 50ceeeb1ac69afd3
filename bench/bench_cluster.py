"""Trials per second of an experiment sweep in this process and on a 2-process LocalCluster.

    .venv/bin/python bench/bench_cluster.py [--trials-per-bound 5] [--duration-s 4] [--workers 2]

A gain sweep of 5 lower bounds x 5 seeds (25 trials, as `softarm experiment gain-sweep` plans
them) runs once in this process (``--workers 1``: no Dask) and once on a LocalCluster of single-
threaded worker processes; both in one run, so the ratio compares like with like. The cluster's
start and each worker's first imports are timed apart from the sweep (a warm-up task per
worker), and the results are checked equal bit for bit. The overhead per task is the time per
no-op task carrying a real TrialTask (the same pickled payload) through the same cluster.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import pickle
import platform
import time

import numpy as np

from app.cli.cluster import Execution, run_tasks
from app.cli.trial_tasks import TrialTask, run_task
from core.experiments import TrialSpec, plant_target
from core.params import load_rig

LOWER_BOUNDS = (1e4, 3e4, 1e5, 3e5, 1e6)


def plan(trials_per_bound: int, duration_s: float) -> list[TrialTask]:
    rig = load_rig()
    target = plant_target(rig, (20e3, 0.0))
    spec = TrialSpec(duration_s=duration_s)
    return [TrialTask((0, kb), f"k_bar={kb:g}", rig, target, dataclasses.replace(spec, seed=k),
                      dataclasses.replace(rig.controller, gain_lower_bound=kb))
            for kb in LOWER_BOUNDS for k in range(trials_per_bound)]


def _identical(a, b) -> bool:
    """Equal bit for bit: arrays by dtype, shape and bytes; dataclasses field by field."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        a, b = np.asarray(a), np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    if dataclasses.is_dataclass(a):
        return type(a) is type(b) and all(_identical(getattr(a, f.name), getattr(b, f.name))
                                          for f in dataclasses.fields(a))
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_identical(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _timed(task: TrialTask):
    """The trial and the CPU seconds its process spent on it (all the process's threads:
    in a worker that includes Dask's own, e.g. its profiler sampling every 10 ms)."""
    c0 = time.process_time()
    result = run_task(task)
    return result, time.process_time() - c0


def _noop(task: TrialTask) -> int:
    # Defined in __main__, so cloudpickle ships it by value; the task still travels whole.
    return task.spec.seed


def _warm(_i: int) -> int:
    import app.cli.trial_tasks  # noqa: F401  (the worker's first import of the trial code)

    return os.getpid()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials-per-bound", type=int, default=5)
    ap.add_argument("--duration-s", type=float, default=4.0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--noop-tasks", type=int, default=200)
    args = ap.parse_args()
    tasks = plan(args.trials_per_bound, args.duration_s)
    n = len(tasks)
    print(f"{n} trials ({len(LOWER_BOUNDS)} k_bar x {args.trials_per_bound} seeds, "
          f"{args.duration_s:g} s simulated each, truth state, 30 Hz); {os.cpu_count()} cores; "
          f"python {platform.python_version()}; load average {os.getloadavg()[0]:.1f} at start")
    print(f"pickled TrialTask: {len(pickle.dumps(tasks[0]))} bytes")

    t0 = time.perf_counter()
    serial = run_tasks(_timed, tasks, Execution(workers=1))
    t_serial = time.perf_counter() - t0
    assert not serial.failures, serial.failures

    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, processes=True,
                      dashboard_address=":0") as cluster, Client(cluster) as client:
        client.wait_for_workers(args.workers)
        t_start = time.perf_counter() - t0
        t0 = time.perf_counter()
        pids = client.gather(client.map(_warm, range(args.workers * 4), pure=False))
        t_warm = time.perf_counter() - t0
        at = Execution(scheduler=cluster.scheduler_address)
        t0 = time.perf_counter()
        parallel = run_tasks(_timed, tasks, at, announce=lambda line: None)
        t_parallel = time.perf_counter() - t0
        t0 = time.perf_counter()
        noop = run_tasks(_noop, tasks * (args.noop_tasks // n + 1), at,
                         announce=lambda line: None)
        t_noop = time.perf_counter() - t0
        n_noop = len(noop.results)
    assert not parallel.failures, parallel.failures
    same = all(_identical(a[0], b[0])
               for a, b in zip(serial.results, parallel.results, strict=True))
    cpu_serial = sum(r[1] for r in serial.results) / n
    cpu_parallel = sum(r[1] for r in parallel.results) / n
    print(f"cluster start ({args.workers} processes): {t_start:.2f} s; first imports on "
          f"{len(set(pids))} workers: {t_warm:.2f} s")
    print(f"serial (--workers 1, no Dask): {t_serial:6.2f} s  {n / t_serial:6.2f} trials/s")
    print(f"LocalCluster, {args.workers} processes: {t_parallel:6.2f} s  "
          f"{n / t_parallel:6.2f} trials/s  (warm cluster)")
    print(f"speed-up: {t_serial / t_parallel:.2f}x; with the cluster's start and warm-up: "
          f"{t_serial / (t_parallel + t_start + t_warm):.2f}x")
    print(f"CPU s per trial: {cpu_serial:.3f} serially, {cpu_parallel:.3f} in the workers "
          f"({cpu_parallel / cpu_serial:.2f}x); wall s per trial serially {t_serial / n:.3f}")
    # A starved box shows here: the ideal is 1.00 core serially and 2.00 on 2 workers.
    print(f"cores the sweep got (its CPU s / wall s): {cpu_serial * n / t_serial:.2f} serially, "
          f"{cpu_parallel * n / t_parallel:.2f} on {args.workers} workers")
    print(f"overhead per task (no-op with a TrialTask, {n_noop} tasks): "
          f"{1e3 * t_noop / n_noop:.2f} ms")
    print(f"results equal to the serial run bit for bit: {same}")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
