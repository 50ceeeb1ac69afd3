"""Which bend directions a rig's muscles can reach (issue 38: "muscle angles that leave a
direction unreachable are stated when the rig loads").

A muscle at angle phi around the backbone, contracting, bends the rod toward phi (its moment
is about the axis perpendicular to phi in the cross-section); pressures are one-signed, so the
bends a set of muscles can make over a stretch of rod are the non-negative combinations of
their directions u_j = (cos phi_j, sin phi_j). Those cover every direction exactly when no
gap between neighbouring angles reaches 180 deg (every open half-plane holds a muscle); the
directions strictly inside a gap of 180 deg or more are out of reach there (the rod's own
weight and elasticity aside: gravity may still bend it that way, the muscles cannot). Pure
geometry of the rig file: no model, no solver.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

from core.params import RigParams, load_rig

__all__ = ["largest_gap", "unreachable_bends", "load_rig3d"]

log = logging.getLogger("softarm.rig")

_TOL = 1e-9


def largest_gap(angles_rad) -> tuple[float, float, float]:
    """(gap, from, to): the largest angle between neighbouring directions, rad, going
    counter-clockwise from ``from`` to ``to`` (both in [0, 2 pi)); one muscle: 2 pi."""
    a = sorted({round(x % (2 * math.pi), 12) for x in angles_rad})
    if not a:
        raise ValueError("no muscle angles")
    if len(a) == 1:
        return 2 * math.pi, a[0], a[0]
    gaps = [(a[(i + 1) % len(a)] - a[i]) % (2 * math.pi) for i in range(len(a))]
    i = max(range(len(a)), key=gaps.__getitem__)
    return gaps[i], a[i], a[(i + 1) % len(a)]


def _stretches(rig: RigParams) -> list[tuple[float, float, tuple[int, ...]]]:
    """The rod cut where the set of muscles acting changes: (s_from, s_to, muscles)."""
    cuts = sorted({0.0, rig.rod.length_m, *(m.span_start_m for m in rig.muscles),
                   *(min(m.span_end_m, rig.rod.length_m) for m in rig.muscles)})
    out: list[tuple[float, float, tuple[int, ...]]] = []
    for a, b in zip(cuts, cuts[1:], strict=False):
        if b - a <= _TOL:
            continue
        mid = 0.5 * (a + b)
        acting = tuple(j for j, m in enumerate(rig.muscles)
                       if m.span_start_m <= mid <= m.span_end_m)
        if out and out[-1][2] == acting and abs(out[-1][1] - a) <= _TOL:
            out[-1] = (out[-1][0], b, acting)
        else:
            out.append((a, b, acting))
    return out


def unreachable_bends(rig: RigParams) -> list[str]:
    """One sentence per stretch of rod whose muscles leave bend directions out of reach, in
    the rig file's terms (degrees, muscle names, metres). A planar rig says nothing: bending in
    its plane only is what it is built for."""
    if rig.planar:
        return []
    notes = []
    for a, b, acting in _stretches(rig):
        where = f"s in [{a:g}, {b:g}] m"
        if not acting:
            notes.append(f"{where}: no muscle acts there (the rod is passive)")
            continue
        names = ", ".join(rig.muscles[j].name for j in acting)
        gap, lo, hi = largest_gap([rig.muscles[j].phi_rad for j in acting])
        if gap < math.pi - _TOL:
            continue
        if len(acting) == 1:
            notes.append(f"{where}: one muscle ({names}) bends toward "
                         f"{math.degrees(lo):g} deg only")
        else:
            notes.append(f"{where}: the muscles {names} leave the bend directions strictly "
                         f"between {math.degrees(lo):g} and {math.degrees(hi):g} deg "
                         f"(counter-clockwise, a {math.degrees(gap):g} deg gap) out of reach")
    return notes


def load_rig3d(path: str | Path) -> RigParams:
    """A rig file read for the 3D modules (planar or not), each direction its muscles leave
    out of reach said as it loads (a warning per stretch of rod: the rig is still usable)."""
    rig = load_rig(path, planar=False)
    for note in unreachable_bends(rig):
        log.warning("%s: %s", rig.name, note)
    return rig
