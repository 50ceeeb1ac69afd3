"""The paper's posture-convergence experiment (section V, Fig. 6), queued on the server through
the REST API with app/client.py: targets recorded at 10, 20 and 30 kPa on one muscle
(``--muscle``, default 1; the rig's other muscles at zero), five trials each, stop criterion
||e_theta|| < 0.15; prints time to converge and mean +- sd of the error over time.

The trials go into the server's experiment queue (/api/queue) as one campaign, and the server
runs them: the arm is vented and left to come to rest before each one, the campaign survives
this script (Ctrl-C leaves the queue running; its trials are in the history under the tag) and
a server restart. A fault, an e-stop or a stopped trial pauses the queue: this script says
so and waits for an operator to resume it (the dashboard's queue panel); it never resumes it.

    .venv/bin/softarm serve &                         # prints the token (or set SOFTARM_TOKEN)
    .venv/bin/python3 examples/campaign.py --token TOKEN [--url http://127.0.0.1:8000]
        [--trials 5] [--pressures 10 20 30] [--muscle 1] [--tag fig6] [--csv samples.csv]

Every trial carries its controller settings: the rig's defaults (GET /api/controller/defaults:
the paper's on the sim rig), whatever the dashboard was last set to, with ``--controller`` JSON
replacing some of them; the settings are printed above the table. Aborted, stopped and
interrupted trials are listed with their reason and left out of the table's statistics (it says
how many); a timeout is a result and counts.

Every trial is tagged (``--tag``, default ``campaign``) so the history finds the campaign again:
GET /api/trials?q=campaign, or LabClient.trials(tag=...).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

from app.client import LabClient, LabError, RigStopped, trial_item

# Trials that did not run to an end of the experiment's own (convergence or timeout): a fault,
# an e-stop, an operator's stop, a server restart. Their error curves say nothing about the
# controller, so they stay out of the means.
EXCLUDED = ("aborted", "stopped", "interrupted")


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


def describe_controller(c: dict) -> str:
    """One line naming every setting a reader needs to rerun the table."""
    parts = [f"mode {c.get('mode')}", f"k_bar {c.get('gain_lower_bound'):g}",
             f"k_theta {c.get('k_theta'):g}", f"stop {c.get('stop_error'):g}",
             f"hold {c.get('hold_s'):g} s", f"P_max {c.get('p_max_kpa'):g} kPa"]
    if c.get("rate_hz") is not None:
        parts.append(f"rate {c['rate_hz']:g} Hz")
    if c.get("model_correction"):
        parts.append("model correction on")
    return ", ".join(parts)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000",
                    help="the server (default: %(default)s)")
    ap.add_argument("--token", default=None,
                    help="the server's token (default: $SOFTARM_TOKEN)")
    ap.add_argument("--pressures", type=float, nargs="+", default=[10.0, 20.0, 30.0],
                    help="kPa on the muscle that make each target (default: 10 20 30)")
    ap.add_argument("--muscle", type=int, default=1,
                    help="the muscle (its board channel, 1..N) that makes the targets "
                    "(default: %(default)s)")
    ap.add_argument("--trials", type=int, default=5,
                    help="trials per target (default: %(default)s)")
    ap.add_argument("--timeout", type=float, default=20.0,
                    help="s per trial before it ends as a timeout (default: %(default)s)")
    ap.add_argument("--rest-window", type=float, default=1.0,
                    help="s the arm must be still (vented) before each trial "
                    "(default: %(default)s)")
    ap.add_argument("--max-wait", type=float, default=3600.0,
                    help="s to wait for the queue, paused time included "
                    "(default: %(default)s)")
    ap.add_argument("--times", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0],
                    help="s at which the error's mean +- sd is tabulated "
                    "(default: 0.5 1 2 3)")
    ap.add_argument("--controller", type=json.loads, default=None, metavar="JSON",
                    help="controller settings replacing the rig's defaults, e.g. "
                    "'{\"gain_lower_bound\": 1e4}' (default: none; the rig's defaults)")
    ap.add_argument("--tag", default="campaign",
                    help="tag put on every trial (default: %(default)s)")
    ap.add_argument("--csv", help="also write every sample (one DataFrame) to this CSV")
    args = ap.parse_args(argv)
    token = args.token or os.environ.get("SOFTARM_TOKEN")
    if not token:
        print("campaign: give --token or set SOFTARM_TOKEN", file=sys.stderr)
        return 2
    if args.controller is not None and not isinstance(args.controller, dict):
        print("campaign: --controller: give a JSON object", file=sys.stderr)
        return 2
    try:
        import pandas  # noqa: F401 - LabClient.samples needs it; say so before any trial runs
    except ImportError:
        print("campaign: needs pandas (the server alone does not install it): "
              ".venv/bin/pip install -e '.[examples]'", file=sys.stderr)
        return 2
    lab = LabClient(args.url, token)
    ids: dict[float, list[int]] = {}
    excluded: list[dict] = []
    try:
        health = lab.health()
        n = int(health["n_muscles"])
        if not 1 <= args.muscle <= n:
            print(f"campaign: --muscle {args.muscle}: the rig has {n} muscles", file=sys.stderr)
            return 2
        # The rig's settings, sent with every trial: a setting changed in the dashboard must
        # not change this experiment.
        controller = {**lab.controller_defaults(), **(args.controller or {})}
        ran_with: dict | None = None
        print(f"rig {health['rig_name']} ({health['rig']}, {n} muscles)")
        # An e-stop or a fault is the operator's to clear: say so before queueing anything.
        lab.check_not_stopped()
        items, keys = [], []
        for p in args.pressures:
            items.append({"kind": "rest", "rest": {"window_s": args.rest_window}})
            keys.append(None)
            for k in range(args.trials):
                target = [p if i == args.muscle - 1 else 0.0 for i in range(n)]
                items.append(trial_item(f"convergence {p:g} kPa #{k + 1}",
                                        target={"from_pressure_kpa": target},
                                        controller=controller, timeout_s=args.timeout,
                                        tags=[args.tag, f"{p:g}kPa"]))
                keys.append(p)
        added = lab.queue.add(items, campaign=args.tag)["items"][-len(items):]
        mine = {item["id"]: key for item, key in zip(added, keys, strict=True)}
        print(f"queued {len(items)} items (campaign:{args.tag}); the server runs them")
        q = lab.queue.start()
        deadline = time.monotonic() + args.max_wait
        reported: set[int] = set()
        paused_said = None
        while True:
            q = lab.queue.state()
            for item in q["items"]:
                key = mine.get(item["id"])
                if key is None or item["id"] in reported or item["status"] in ("queued",
                                                                                 "running"):
                    continue
                reported.add(item["id"])
                if item["trial_id"] is None:
                    print(f"  item {item['id']} {item['status']}: {item['message']}")
                    continue
                t = lab.trial(item["trial_id"])
                ran_with = ran_with or t["controller"]
                tc = t["time_to_converge_s"]
                reason = f" ({t['reason']})" if t.get("reason") else ""
                print(f"  {key:4.0f} kPa {t['name'].rpartition(' ')[2]}: {t['status']:<9} "
                      f"t_conv {'-' if tc is None else f'{tc:.2f} s'}  final "
                      f"{t['final_pressure_kpa']} kPa{reason}", flush=True)
                if t["status"] in EXCLUDED:
                    excluded.append(t)
                else:
                    ids.setdefault(key, []).append(t["id"])
            left = [i for i in q["items"] if i["id"] in mine and i["status"] in ("queued",
                                                                               "running")]
            if not left:
                break
            if q["state"] == "paused" and q["reason"] != paused_said:
                paused_said = q["reason"]
                print(f"queue paused: {q['reason']}; waiting for an operator to resume it "
                      "(dashboard, queue panel)", flush=True)
            if time.monotonic() > deadline:
                print(f"campaign: gave up after {args.max_wait:g} s with {len(left)} items "
                      "left in the queue (they stay queued)", file=sys.stderr)
                break
            time.sleep(0.5)
        kept = [i for group in ids.values() for i in group]
        df = lab.samples(kept) if kept else None
    except RigStopped as exc:
        # The trials run so far are recorded; rerun once the rig is cleared.
        print(f"campaign: stopped: {exc.message}", file=sys.stderr)
        return 3
    except LabError as exc:
        print(f"campaign: {exc}", file=sys.stderr)
        return 1
    if args.csv and df is not None:
        df.to_csv(args.csv, index=False)
        print(f"wrote {len(df)} samples to {args.csv}")
    # The settings as the server recorded them (the first trial's record: all were sent alike).
    print(f"\ncontroller: {describe_controller(ran_with or controller)}; "
          f"timeout {args.timeout:g} s")
    if excluded:
        listed = ", ".join("#{} {}: {}".format(t["id"], t["status"], t.get("reason") or "no reason")
                           for t in excluded)
        print(f"excluded from the statistics: {len(excluded)} trial"
              f"{'s' if len(excluded) != 1 else ''} that did not run to an end ({listed})")
    head = " | ".join(f"e(t={t:g}s)" for t in args.times)
    print(f"\n| target | converged | t_conv s | final P{args.muscle} kPa | {head} |")
    print("|---" * (4 + len(args.times)) + "|")
    for p in args.pressures:
        group = ids.get(p, [])
        dropped = sum(1 for t in excluded if t["name"].startswith(f"convergence {p:g} kPa "))
        note = f" ({dropped} excluded)" if dropped else ""
        if not group or df is None:
            print(f"| {p:g} kPa{note} | 0/0 | - | - | " + " | ".join("-" for _ in args.times)
                  + " |")
            continue
        trials = df[df["trial_id"].isin(group)].groupby("trial_id")
        first = trials.first()
        conv = first[first["status"] == "converged"]
        cells = [mean_sd([error_at(g, ts) for _, g in trials]) for ts in args.times]
        final_p = [float(g[f"command{args.muscle}_kpa"].iloc[-1]) for _, g in trials]
        print(f"| {p:g} kPa{note} | {len(conv)}/{len(first)} | "
              f"{mean_sd(list(conv['time_to_converge_s']))} | {mean_sd(final_p)} | "
              + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
