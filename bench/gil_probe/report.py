"""What bench/gil_probe saw: per process, the collections over 10 ms, and for the server the
missed periods and the GIL stalls over 30 ms (seconds from the first record)."""

import glob
import json
import os
import sys

DIR = os.environ.get("SOFTARM_GIL_PROBE_DIR", "/tmp/softarm-gil-probe")
STACKS = "--stacks" in sys.argv

for path in sorted(glob.glob(os.path.join(DIR, "probe.*.json"))):
    d = json.load(open(path))
    times = [c[0] for c in d["collections"]] + [s[0] for s in d["stalls"]]
    if not times:
        continue
    t0 = min(times)
    print(f"{' '.join(d['argv'])[:90]}: {len(d['collections'])} collections")
    for t, gen, dur, thread in d["collections"]:
        if dur > 0.010:
            print(f"  gc {t - t0:7.1f} s  gen {gen}  {dur * 1e3:6.1f} ms  {thread}")
    if d["missed"] or d["stalls"]:
        print("  missed periods (s, n):", [(round(t - t0, 1), n) for t, n in d["missed"]])
        for t, gap, stacks in d["stalls"]:
            if gap > 0.030:
                print(f"  stall {t - t0:7.1f} s  {gap * 1e3:6.1f} ms")
                if STACKS:
                    for name, st in stacks.items():
                        print(f"      {name[:24]:24} {' <- '.join(reversed(st))[:200]}")
