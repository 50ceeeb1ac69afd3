"""`softarm shape`: the equilibrium shape at a pressure pair (the statics solver)."""

from __future__ import annotations

import argparse
import json
import math

from core.params import load_rig
from core.statics import StaticsSolver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("shape", help="equilibrium shape at given muscle pressures")
    p.add_argument("--p1-kpa", type=float, required=True, help="muscle 1 pressure, kPa")
    p.add_argument("--p2-kpa", type=float, required=True, help="muscle 2 pressure, kPa")
    p.add_argument("--rig", default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", default=None, metavar="PNG", help="also draw the shape to a PNG")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    for flag, value, top_pa in (("--p1-kpa", args.p1_kpa, rig.max_pressures_pa[0]),
                                ("--p2-kpa", args.p2_kpa, rig.max_pressures_pa[1])):
        if not (math.isfinite(value) and 0.0 <= value <= top_pa * 1e-3):
            raise ValueError(f"{flag} {value:g} lies outside [0, {top_pa * 1e-3:g}] kPa "
                             f"(muscle {flag[3]}'s range on rig '{rig.name}')")
    shape = StaticsSolver(rig).solve((args.p1_kpa * 1e3, args.p2_kpa * 1e3))
    tip = shape.tip_m
    if args.json:
        print(json.dumps({
            "p_kpa": [args.p1_kpa, args.p2_kpa],
            "tip_y_m": round(float(tip[0]), 6),
            "tip_z_m": round(float(tip[1]), 6),
            "theta_markers_rad": [round(float(v), 6) for v in shape.theta_markers_rad],
            "s_markers_m": list(rig.grid.marker_s_m),
        }))
    else:
        print(f"P = ({args.p1_kpa:g}, {args.p2_kpa:g}) kPa on rig '{rig.name}'")
        print(f"tip  y = {tip[0]:+.4f} m   z = {tip[1]:+.4f} m (z down from the clamp)")
        print("marker  s [m]   theta [rad]")
        for i, (s, th) in enumerate(zip(rig.grid.marker_s_m, shape.theta_markers_rad,
                                        strict=True)):
            print(f"  {i + 1:2d}    {s:.3f}   {th:+.4f}")
    if args.plot:
        from app.plots import plot_shapes

        plot_shapes([shape], [f"{args.p1_kpa:g} / {args.p2_kpa:g} kPa"], args.plot)
        print(f"wrote {args.plot}")
    return 0
