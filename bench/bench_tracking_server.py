"""Tracking trials through the server (issue 26), measured: one periodic trial per frequency
through REST on the default path (LiveServer: the twin process, SerialBoard on its pty, the
twin's true shape), the rig's default controller, its summary as the record stores it and how
long the start's answer took; and what a start costs before the answer
(app.server.services.trajectories.resolve_trajectory: the periodic statics table, a sequence) with
the
cost of one Trajectory.at call, on both sim rigs.

    .venv/bin/python bench/bench_tracking_server.py [--frequencies 0.1 0.2] [--cycles 2]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.server.api.schemas import TrajectorySpec  # noqa: E402
from app.server.lab import Lab  # noqa: E402
from app.server.services.trajectories import resolve_trajectory  # noqa: E402
from app.server.settings import Settings  # noqa: E402
from tests.helpers.server_harness import LiveServer  # noqa: E402


def trials(frequencies: list[float], cycles: float) -> None:
    with LiveServer(Path(tempfile.mkdtemp())) as srv:
        for f in frequencies:
            duration = cycles / f
            body = {"name": f"swing {f:g}", "target": {"trajectory": {
                "kind": "periodic", "between": [{"from_pressure_kpa": [10, 0]},
                                                {"from_pressure_kpa": [0, 10]}],
                "frequency_hz": f, "duration_s": duration}}}
            t0 = time.perf_counter()
            r = srv.http.post("/api/trials", json=body)
            answer_ms = (time.perf_counter() - t0) * 1e3
            assert r.status_code == 201, r.text
            trial = srv.wait_trial_end(r.json()["id"], 10 * duration + 60)
            t = trial["tracking"]
            print(f"| {f:g} Hz | {duration:g} s | {trial['status']} | {trial['samples_count']} | "
                  f"{t['rms_error_after_first_cycle']} | {t['worst_error']} | {t['lag_s']} | "
                  f"{answer_ms:.0f} ms |", flush=True)
            srv.http.post("/api/pressure", json={"pressure_kpa": [0, 0]})
            time.sleep(3.0)  # let the arm hang again before the next


def starts() -> None:
    for rig, a, b in (("rigs/sim.toml", [10, 0], [0, 10]),
                      ("rigs/sim_2section.toml", [0, 15, 15, 0], [15, 0, 15, 0])):
        lab = Lab(Settings(rig=ROOT / rig, db=Path(tempfile.mkdtemp()) / "x.db", viser=False))
        for kind in ("periodic", "sequence"):
            shapes = [{"from_pressure_kpa": a}, {"from_pressure_kpa": b}]
            spec = (TrajectorySpec(kind="periodic", between=shapes, frequency_hz=0.1,
                                   duration_s=30.0) if kind == "periodic" else
                    TrajectorySpec(kind="sequence", targets=shapes, hold_s=1.0,
                                   transition_s=2.0))
            times = []
            for _ in range(3):
                t0 = time.perf_counter()
                built = resolve_trajectory(lab, spec)
                times.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            for k in range(1000):
                built.trajectory.at(k / 30.0)
            at_us = (time.perf_counter() - t0) / 1000 * 1e6
            print(f"| {rig} | {kind} | {min(times) * 1e3:.0f}–{max(times) * 1e3:.0f} ms | "
                  f"{at_us:.0f} µs |", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frequencies", type=float, nargs="+", default=[0.1, 0.2])
    ap.add_argument("--cycles", type=float, default=2.0)
    args = ap.parse_args()
    print("| frequency | duration | status | samples | RMS after 1st cycle | worst | lag s "
          "| POST answered |\n|---|---|---|---|---|---|---|---|")
    trials(args.frequencies, args.cycles)
    print("\n| rig | kind | resolve (3 runs) | Trajectory.at |\n|---|---|---|---|")
    starts()


if __name__ == "__main__":
    main()
