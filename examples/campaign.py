"""The paper's posture-convergence experiment (section V, Fig. 6), scripted through the REST API
the way a lab would: targets recorded at 10, 20 and 30 kPa on muscle 1, five trials each, stop
criterion ||e_theta|| < 0.15; prints time to converge and mean +- sd of the error over time.

    softarm serve &                      # prints the token; or set SOFTARM_TOKEN for both
    python examples/campaign.py --token TOKEN [--url http://127.0.0.1:8000] [--trials 5]

Only the standard library: it runs from any lab machine that can reach the server.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import urllib.error
import urllib.request


class Api:
    def __init__(self, url: str, token: str) -> None:
        self.url = url.rstrip("/")
        self.token = token

    def call(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url + path, data=data, method=method, headers={
            "Authorization": f"Bearer {self.token}", "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as resp:
                return json.loads(resp.read() or b"null")
        except urllib.error.HTTPError as exc:
            raise SystemExit(f"{method} {path}: {exc.code} {exc.read().decode()}") from exc
        except urllib.error.URLError as exc:
            raise SystemExit(f"{method} {self.url}{path}: {exc.reason}") from exc


def settle_at_rest(api: Api, rest_s: float) -> None:
    """Back to zero pressure (resume first if a fault is latched) and let the arm hang."""
    state = api.call("GET", "/api/state")
    if state["state"] in ("fault", "estop"):
        api.call("POST", "/api/resume")
    api.call("POST", "/api/pressure", {"pressure_kpa": [0, 0]})
    time.sleep(rest_s)


def run_trial(api: Api, name: str, pressure_kpa: float, timeout_s: float) -> dict:
    created = api.call("POST", "/api/trials", {
        "name": name, "target": {"from_pressure_kpa": [pressure_kpa, 0]}, "timeout_s": timeout_s})
    tid = created["id"]
    while (trial := api.call("GET", f"/api/trials/{tid}"))["status"] == "running":
        time.sleep(0.2)
    trial["samples"] = api.call("GET", f"/api/trials/{tid}/samples")["samples"]
    return trial


def error_at(samples: list[dict], t_s: float) -> float | None:
    """The error at time t (the last sample at or before it; the final one after the end)."""
    best = None
    for s in samples:
        if s["t_s"] <= t_s + 1e-9 and s["error_norm"] is not None:
            best = s["error_norm"]
    return best


def mean_sd(values: list[float]) -> str:
    values = [v for v in values if v is not None]
    if not values:
        return "-"
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return f"{statistics.mean(values):.3f}+-{sd:.3f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--token", default=os.environ.get("SOFTARM_TOKEN"))
    ap.add_argument("--pressures", type=float, nargs="+", default=[10.0, 20.0, 30.0])
    ap.add_argument("--trials", type=int, default=5)
    ap.add_argument("--timeout", type=float, default=20.0)
    ap.add_argument("--rest", type=float, default=3.0, help="s at zero pressure before a trial")
    ap.add_argument("--times", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    args = ap.parse_args(argv)
    if not args.token:
        print("campaign: give --token or set SOFTARM_TOKEN", file=sys.stderr)
        return 2
    api = Api(args.url, args.token)
    health = api.call("GET", "/api/health")
    ctl = api.call("GET", "/api/controller")
    print(f"rig {health['rig_name']} ({health['rig']}), mode {ctl['mode']}, "
          f"k_bar {ctl['gain_lower_bound']:g}, stop {ctl['stop_error']}, hold {ctl['hold_s']} s")
    rows = []
    for p in args.pressures:
        trials = []
        for k in range(args.trials):
            settle_at_rest(api, args.rest)
            t = run_trial(api, f"convergence {p:g} kPa #{k + 1}", p, args.timeout)
            tc = t["time_to_converge_s"]
            print(f"  {p:4.0f} kPa #{k + 1}: {t['status']:<9} t_conv "
                  f"{'-' if tc is None else f'{tc:.2f} s'}  final {t['final_pressure_kpa']} kPa",
                  flush=True)
            trials.append(t)
        rows.append((p, trials))
    settle_at_rest(api, 0.0)
    head = " | ".join(f"e(t={t:g}s)" for t in args.times)
    print(f"\n| target | converged | t_conv s | final P1 kPa | {head} |")
    print("|---" * (4 + len(args.times)) + "|")
    for p, trials in rows:
        conv = [t for t in trials if t["status"] == "converged"]
        cells = [mean_sd([error_at(t["samples"], ts) for t in trials]) for ts in args.times]
        print(f"| {p:g} kPa | {len(conv)}/{len(trials)} | "
              f"{mean_sd([t['time_to_converge_s'] for t in conv])} | "
              f"{mean_sd([t['final_pressure_kpa'][0] for t in trials if t['final_pressure_kpa']])}"
              f" | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
