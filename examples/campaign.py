"""The paper's posture-convergence experiment (section V, Fig. 6), scripted through the REST API
with app/client.py: targets recorded at 10, 20 and 30 kPa on one muscle (``--muscle``, default 1;
the rig's other muscles at zero), five trials each, stop criterion ||e_theta|| < 0.15; prints
time to converge and mean +- sd of the error over time.

    .venv/bin/softarm serve &                         # prints the token (or set SOFTARM_TOKEN)
    .venv/bin/python3 examples/campaign.py --token TOKEN [--url http://127.0.0.1:8000]
        [--trials 5] [--pressures 10 20 30] [--muscle 1] [--tag fig6] [--csv samples.csv]

Every trial is tagged (``--tag``, default ``campaign``) so the history finds the campaign again:
GET /api/trials?q=campaign, or LabClient.trials(tag=...).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys

from app.client import LabClient, LabError, RigStopped


def error_at(df, t_s: float) -> float | None:
    """The error at time t (the last sample at or before it; the final one after the end)."""
    before = df[(df["t_s"] <= t_s + 1e-9) & df["error_norm"].notna()]
    return None if before.empty else float(before["error_norm"].iloc[-1])


def mean_sd(values: list[float | None]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.3f}+-{sd:.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=os.environ.get("SOFTARM_TOKEN"),
                    help="the server's token (default: $SOFTARM_TOKEN)")
    ap.add_argument("--pressures", type=float, nargs="+", default=[10.0, 20.0, 30.0],
                    help="kPa on the muscle that make each target")
    ap.add_argument("--muscle", type=int, default=1,
                    help="the muscle (its board channel, 1..N) that makes the targets")
    ap.add_argument("--trials", type=int, default=5, help="trials per target")
    ap.add_argument("--timeout", type=float, default=20.0, help="s per trial")
    ap.add_argument("--rest", type=float, default=3.0, help="s at zero pressure before a trial")
    ap.add_argument("--times", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0],
                    help="s at which the error's mean +- sd is tabulated")
    ap.add_argument("--tag", default="campaign", help="tag put on every trial")
    ap.add_argument("--csv", help="also write every sample (one DataFrame) to this CSV")
    args = ap.parse_args(argv)
    if not args.token:
        print("campaign: give --token or set SOFTARM_TOKEN", file=sys.stderr)
        return 2
    lab = LabClient(args.url, args.token)
    try:
        health = lab.health()
        n = int(health["n_muscles"])
        if not 1 <= args.muscle <= n:
            print(f"campaign: --muscle {args.muscle}: the rig has {n} muscles", file=sys.stderr)
            return 2
        ctl = lab.request("GET", "/api/controller")
        print(f"rig {health['rig_name']} ({health['rig']}), mode {ctl['mode']}, "
              f"k_bar {ctl['gain_lower_bound']:g}, stop {ctl['stop_error']}, "
              f"hold {ctl['hold_s']} s")
        ids: dict[float, list[int]] = {}
        for p in args.pressures:
            for k in range(args.trials):
                lab.rest(args.rest)
                target = [p if i == args.muscle - 1 else 0.0 for i in range(n)]
                t = lab.run_trial(f"convergence {p:g} kPa #{k + 1}", from_pressure_kpa=target,
                                  timeout_s=args.timeout, tags=[args.tag, f"{p:g}kPa"])
                tc = t["time_to_converge_s"]
                print(f"  {p:4.0f} kPa #{k + 1}: {t['status']:<9} t_conv "
                      f"{'-' if tc is None else f'{tc:.2f} s'}  final "
                      f"{t['final_pressure_kpa']} kPa", flush=True)
                ids.setdefault(p, []).append(t["id"])
        lab.rest(0.0)
        df = lab.samples([i for group in ids.values() for i in group])
    except RigStopped as exc:
        # An e-stop or a fault is the operator's to clear: stop here and say so (the trials
        # run so far are recorded; rerun once the rig is cleared).
        print(f"campaign: stopped: {exc.message}", file=sys.stderr)
        return 3
    except LabError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 1
    if args.csv:
        df.to_csv(args.csv, index=False)
        print(f"wrote {len(df)} samples to {args.csv}")
    head = " | ".join(f"e(t={t:g}s)" for t in args.times)
    print(f"\n| target | converged | t_conv s | final P{args.muscle} kPa | {head} |")
    print("|---" * (4 + len(args.times)) + "|")
    for p, group in ids.items():
        trials = df[df["trial_id"].isin(group)].groupby("trial_id")
        first = trials.first()
        conv = first[first["status"] == "converged"]
        cells = [mean_sd([error_at(g, ts) for _, g in trials]) for ts in args.times]
        final_p1 = [float(g[f"command{args.muscle}_kpa"].iloc[-1]) for _, g in trials]
        print(f"| {p:g} kPa | {len(conv)}/{len(first)} | "
              f"{mean_sd(list(conv['time_to_converge_s']))} | {mean_sd(final_p1)} | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
