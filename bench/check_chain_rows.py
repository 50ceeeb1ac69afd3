"""Rerun the chain rows of docs/results.md ("Issue 34") and fail on a drift above 2 %.

    .venv/bin/python bench/check_chain_rows.py            # rerun, compare, exit 1 on drift
    .venv/bin/python bench/check_chain_rows.py --record   # rewrite bench/chain_rows.json

Each row is a `softarm experiment` command on the chain twin (seeded, deterministic: the same
figures on any box and any number of workers), and the figures docs/results.md quotes from
it. ``bench/chain_rows.json`` holds those figures as recorded; this script reruns every
command into a temporary folder, reads the same figures from its JSON and compares: a figure
drifts when it moved by more than 2 % of the recorded value (0.002 absolute for figures near
zero, an overshoot of 0.000), or a count (converged) changed at all. It is not a test (the
suite never runs the closed loop this long); run it after a change to core/.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RECORD = Path(__file__).with_name("chain_rows.json")
RELATIVE = 0.02
ABSOLUTE = 0.002

# name -> the command's arguments after `softarm experiment` (the --out folder is added).
ROWS = {
    "fig6_defaults": ["convergence", "--pressures-kpa", "10", "20", "30", "--trials", "3",
                      "--seed", "5", "--duration-s", "8"],
    "fig6_paper_form": ["convergence", "--pressures-kpa", "10", "20", "30", "--trials", "3",
                        "--seed", "5", "--duration-s", "8", "--no-model-correction"],
    "corners_defaults": ["convergence", "--pressures-kpa", "10", "20", "30", "--trials", "3",
                         "--seed", "5", "--duration-s", "8", "--perturbation", "0",
                         "--sweep", "plant.muscle_force_scale=0.75,1.25",
                         "--sweep", "plant.youngs_modulus_scale=0.7,1.3"],
    "tracking_p_0.2hz": ["tracking", "--frequency-hz", "0.2", "--trials", "3", "--seed", "5",
                         "--mode", "p"],
}


def _figures(name: str, data: dict) -> dict[str, float]:
    """The figures a row's JSON gives, flat: 'point/target/field' -> value."""
    out: dict[str, float] = {}
    points = data.get("sweep") or [{"point": {}, **data}]
    for entry in points:
        where = ",".join(f"{k}={v:g}" for k, v in entry["point"].items()) or "-"
        if "per_pressure" in entry:
            for target, s in entry["per_pressure"].items():
                for field in ("converged", "time_to_converge_s_mean", "final_error_mean",
                              "overshoot_rad_mean", "static_mismatch"):
                    if s.get(field) is not None:
                        out[f"{where}/{target} kPa/{field}"] = float(s[field])
        if "per_frequency" in entry:
            for f, s in entry["per_frequency"].items():
                for field in ("rms_mean", "worst_mean", "lag_mean", "truth_rms_mean"):
                    if s.get(field) is not None:
                        out[f"{where}/{f} Hz/{field}"] = float(s[field])
    return out


def _run(name: str, argv: list[str], folder: Path, workers: int) -> dict[str, float]:
    from app.cli import main

    out = folder / name
    rc = main(["experiment", *argv, "--workers", str(workers), "--out", str(out)])
    if rc != 0:
        raise SystemExit(f"{name}: softarm experiment exited {rc}")
    (stem,) = [p for p in out.glob("*.json") if not p.name.endswith(".cost.json")]
    return _figures(name, json.loads(stem.read_text()))


def _drifted(old: float, new: float, field: str) -> bool:
    if field.endswith("converged"):
        return old != new
    return abs(new - old) > max(RELATIVE * abs(old), ABSOLUTE)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--record", action="store_true", help="rewrite bench/chain_rows.json")
    p.add_argument("--workers", type=int, default=2, help="Dask workers (1: in this process)")
    p.add_argument("--only", nargs="+", choices=sorted(ROWS), default=None)
    args = p.parse_args(argv)
    names = args.only or list(ROWS)
    with tempfile.TemporaryDirectory() as tmp:
        got = {n: _run(n, ROWS[n], Path(tmp), args.workers) for n in names}
    if args.record:
        kept = json.loads(RECORD.read_text()) if RECORD.exists() else {}
        kept.update({n: {"command": "softarm experiment " + " ".join(ROWS[n]), "figures": got[n]}
                     for n in names})
        RECORD.write_text(json.dumps(kept, indent=1, sort_keys=True) + "\n")
        print(f"recorded {len(names)} rows in {RECORD}")
        return 0
    recorded = json.loads(RECORD.read_text())
    bad = 0
    for n in names:
        want = recorded[n]["figures"]
        for key, old in want.items():
            new = got[n].get(key)
            field = key.rsplit("/", 1)[-1]
            drift = new is None or _drifted(old, new, field)
            bad += drift
            mark = "DRIFT" if drift else "ok"
            print(f"{mark:5} {n}: {key}: recorded {old:.4g}, now "
                  f"{'missing' if new is None else format(new, '.4g')}")
    print(f"{bad} figure(s) drifted by more than {RELATIVE:.0%}" if bad
          else "every chain figure within 2 % of docs/results.md")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
