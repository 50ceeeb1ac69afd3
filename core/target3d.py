"""Targets for a 3D rig (issue 38): the shapes the loop's ``Target`` carries for an arm whose
muscles sit around the backbone, made from pressures or from a bend per section.

- From pressures: the 3D statics (core/rod3d.py ``Statics3D``) with the arm's muscle law, no
  slack past eps_max, as the planar lab's targets (app/server/lab.py ``target_statics``): the
  shape the arm settles at. Found by continuation from the straight rod.
- From a bend per section: a section is the muscles that share one span; its bend direction
  psi (around the backbone, the muscles' phi convention: the rod bends toward a muscle at
  phi) and magnitude P give the two muscles either side of psi the linear moment model's
  non-negative split times P (``bracket_weights``): P on a muscle when
  psi is its angle. A direction no muscle of the section can bend toward (a gap of 180 deg
  or more) is refused, naming the gap; a split that asks more than a muscle's limit is
  refused with the largest magnitude that direction allows.

A target's frames are the observable ones (core/estimation3d.py): the shape's frames at the
markers (core.rod3d.frames_at) and on the grid (its segments), each set with its twist
dropped by parallel transport of the clamp's frame along its tangents; so a camera estimate
of the target's shape is the target at the markers to the estimate's precision. ``theta_*``
hold their bend angles (core.estimation.bend_angles), what planar plots show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from core.estimation import bend_angles
from core.estimation3d import observable_frames
from core.loop import Target
from core.params import RigParams
from core.rod3d import MuscleLayout3D, Statics3D, frames_at, transport_frames

__all__ = ["Section", "sections_of", "target3d_from_pressures", "bend_pressures",
           "target3d_from_rotations", "Target3DError", "bracket_weights"]


class Target3DError(ValueError):
    """A 3D target that cannot be made: ``field`` names the offending input."""

    def __init__(self, message: str, field: str = "") -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Section:
    """The muscles sharing one span of the rod (board channels, in the rig's order)."""

    span_m: tuple[float, float]
    channels: tuple[int, ...]


def sections_of(rig: RigParams) -> list[Section]:
    """The rig's sections from the clamp outward: one per distinct muscle span."""
    spans: dict[tuple[float, float], list[int]] = {}
    for j, m in enumerate(rig.muscles):
        spans.setdefault((float(m.span_start_m), float(m.span_end_m)), []).append(j)
    return [Section(span, tuple(ch)) for span, ch in sorted(spans.items())]


def target3d_from_rotations(statics: Statics3D, rotations: np.ndarray, source: str,
                            pressures_pa=None) -> Target:
    """The Target of segment frames ``rotations`` (n, 3, 3) on the statics' grid."""
    model = statics.model
    rot = np.asarray(rotations, float)
    clamp = model.clamp_rotation
    # The frames the cameras can see (core/estimation3d.py): the shape's twist dropped, as
    # it is from every estimate the loop compares with this target.
    markers = observable_frames(frames_at(model.grid, rot, clamp), clamp)
    # On the grid, the shape's own tangents with the twist dropped the same way (the planar
    # target's rule: the statics' theta on the grid, not one interpolated from the markers:
    # with those the 3D QP at the target itself asked 1529/9/9 Pa of a 1500/0/0 Pa shape, a
    # realizability residual of 2.05 against 0.0003 now).
    on_grid = transport_frames(clamp, rot[:, :, 2])
    tangent = clamp[:, 2]
    tip = model.centreline(rot)[-1]
    return Target(bend_angles(markers, tangent), bend_angles(on_grid, tangent), source,
                  None if pressures_pa is None else tuple(float(v) for v in pressures_pa),
                  rotations_markers=markers, rotations_grid=on_grid,
                  tip_m=(float(tip[0]), float(tip[1]), float(tip[2])))


def target3d_from_pressures(statics: Statics3D, pressures_pa, source: str = "pressure"
                            ) -> Target:
    """The static shape at ``pressures_pa`` (one per muscle, Pa) as a Target."""
    shape = statics.solve(pressures_pa)
    return target3d_from_rotations(statics, shape.rotations, source, shape.pressures_pa)


def bend_pressures(rig: RigParams, layout: MuscleLayout3D, bends: list[tuple[float, float]],
                   max_pressures_pa=None) -> np.ndarray:
    """(N,) pressures for one (direction psi rad, magnitude Pa) per section, from the clamp
    outward (sections_of). Target3DError when a direction is out of a section's reach or the
    split asks more than a muscle's limit (``max_pressures_pa``, default the rig's)."""
    sections = sections_of(rig)
    if len(bends) != len(sections):
        raise Target3DError(f"need one bend per section ({len(sections)}: "
                            + ", ".join(f"{s.span_m[0]:g}-{s.span_m[1]:g} m" for s in sections)
                            + f"), got {len(bends)}", "bends")
    limits = np.asarray(rig.max_pressures_pa if max_pressures_pa is None else max_pressures_pa,
                        float)
    p = np.zeros(rig.n_muscles)
    for i, (section, (psi, magnitude)) in enumerate(zip(sections, bends, strict=True)):
        where = f"bends[{i}]"
        if not (math.isfinite(psi) and math.isfinite(magnitude)):
            raise Target3DError(f"{where}: direction and magnitude must be finite", where)
        if magnitude < 0:
            raise Target3DError(f"{where}.magnitude: must be >= 0, got {magnitude:g} Pa", where)
        if magnitude == 0:
            continue
        sub = MuscleLayout3D(tuple(layout.angles_rad[j] for j in section.channels),
                             tuple(layout.offsets_m[j] for j in section.channels))
        if sub.n < 2 or sub.largest_gap_rad() >= math.pi - 1e-9:
            note = sub.reach_note() or "a single muscle bends one way only"
            if not _on_a_muscle(sub, psi):
                raise Target3DError(f"{where}.direction: {math.degrees(psi) % 360:.0f} deg is "
                                    f"out of reach of section {i + 1}: {note}", where)
            w = np.array([1.0 if abs(_wrap(psi - a)) < 1e-6 else 0.0 for a in sub.angles_rad])
        else:
            w = bracket_weights(sub, psi)
        need = magnitude * w
        over = need > limits[list(section.channels)] * (1 + 1e-9)
        if np.any(over):
            ratio = float(np.min(limits[list(section.channels)][w > 0] / w[w > 0]))
            raise Target3DError(
                f"{where}.magnitude: {magnitude / 1e3:g} kPa toward "
                f"{math.degrees(psi) % 360:.0f} deg needs more than a muscle's limit; at most "
                f"{ratio / 1e3:.3g} kPa that way", where)
        p[list(section.channels)] = need
    return p


def bracket_weights(layout: MuscleLayout3D, psi: float) -> np.ndarray:
    """(N,) the linear moment model's non-negative pressures (per unit) for a bend toward
    ``psi`` from the two muscles either side of it: sum w_i n_i = u_psi on a ring whose
    neighbours are less than 180 deg apart."""
    phi = np.mod(np.array(layout.angles_rad, float), 2 * math.pi)
    order = np.argsort(phi)
    ang = phi[order]
    x = math.fmod(psi - ang[0], 2 * math.pi) % (2 * math.pi) + ang[0]
    j = int(np.searchsorted(ang, x, side="right") - 1) % len(ang)
    a, b = ang[j], ang[(j + 1) % len(ang)]
    gap = (b - a) % (2 * math.pi)
    off = (x - a) % (2 * math.pi)
    w = np.zeros(len(phi))
    w[order[j]] = math.sin(gap - off) / math.sin(gap)
    w[order[(j + 1) % len(ang)]] += math.sin(off) / math.sin(gap)
    return w


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _on_a_muscle(layout: MuscleLayout3D, psi: float) -> bool:
    return any(abs(_wrap(psi - a)) < 1e-6 for a in layout.angles_rad)
