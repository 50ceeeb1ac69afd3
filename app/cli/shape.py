"""`softarm shape`: the equilibrium shape at given muscle pressures (the statics solver)."""

from __future__ import annotations

import argparse
import json

from core.params import RigParams, load_rig
from core.pressure import PressureError, PressureLimits
from core.statics import StaticsSolver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("shape", help="equilibrium shape at given muscle pressures")
    p.add_argument("--pressures-kpa", type=float, nargs="+", default=None, metavar="P",
                   help="one pressure per muscle, kPa, in the rig's muscle order")
    p.add_argument("--p1-kpa", type=float, default=None,
                   help="muscle 1 pressure, kPa (two-muscle rigs; with --p2-kpa)")
    p.add_argument("--p2-kpa", type=float, default=None, help="muscle 2 pressure, kPa")
    p.add_argument("--rig", default=None, help="rig file (default rigs/sim.toml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plot", default=None, metavar="PNG", help="also draw the shape to a PNG")
    p.set_defaults(handler=run)


def pressures_from_args(args: argparse.Namespace, rig: RigParams) -> list[float]:
    """The pressures (kPa) the command line gives, one per muscle, each within its range."""
    pair = (args.p1_kpa, args.p2_kpa)
    if args.pressures_kpa is not None:
        if any(v is not None for v in pair):
            raise ValueError("give --pressures-kpa or --p1-kpa/--p2-kpa, not both")
        values, flags = list(args.pressures_kpa), None
    elif all(v is not None for v in pair):
        values, flags = list(pair), ("--p1-kpa", "--p2-kpa")
    elif any(v is not None for v in pair):
        raise ValueError("--p1-kpa and --p2-kpa go together")
    else:
        raise ValueError("give the pressures: --pressures-kpa P1 ... PN (one per muscle)")
    if len(values) != rig.n_muscles:
        raise ValueError(f"{len(values)} pressures given; rig '{rig.name}' has "
                         f"{rig.n_muscles} muscles ({', '.join(rig.muscle_names)}), one "
                         "pressure each")
    try:
        PressureLimits.of(rig.max_pressures_pa).check(values, scale=1e3)
    except PressureError as exc:
        i = exc.index or 0
        flag = flags[i] if flags else f"--pressures-kpa[{i + 1}]"
        raise ValueError(f"{flag} {exc.value:g} lies outside [0, {exc.top:g}] kPa "
                         f"(muscle {i + 1}, {rig.muscles[i].name}'s range on rig "
                         f"'{rig.name}')") from None
    return values


def run(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    p_kpa = pressures_from_args(args, rig)
    shape = StaticsSolver(rig).solve([v * 1e3 for v in p_kpa])
    tip = shape.tip_m
    label = ", ".join(f"{v:g}" for v in p_kpa)
    if args.json:
        print(json.dumps({
            "p_kpa": p_kpa,
            "muscles": list(rig.muscle_names),
            "tip_y_m": round(float(tip[0]), 6),
            "tip_z_m": round(float(tip[1]), 6),
            "theta_markers_rad": [round(float(v), 6) for v in shape.theta_markers_rad],
            "s_markers_m": list(rig.grid.marker_s_m),
        }))
    else:
        print(f"P = ({label}) kPa on rig '{rig.name}' ({', '.join(rig.muscle_names)})")
        print(f"tip  y = {tip[0]:+.4f} m   z = {tip[1]:+.4f} m (z down from the clamp)")
        print("marker  s [m]   theta [rad]")
        for i, (s, th) in enumerate(zip(rig.grid.marker_s_m, shape.theta_markers_rad,
                                        strict=True)):
            print(f"  {i + 1:2d}    {s:.3f}   {th:+.4f}")
    if args.plot:
        from app.cli.plots import plot_shapes

        plot_shapes([shape], [" / ".join(f"{v:g}" for v in p_kpa) + " kPa"], args.plot)
        print(f"wrote {args.plot}")
    return 0
