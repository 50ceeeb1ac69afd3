"""Pressure vectors on the command line: "P1,P2,...,PN" in kPa, one value per muscle of the rig.

One parser for every command that takes them (``experiment convergence --targets-kpa``,
``calibrate --pressures-kpa``), so the rule and the message are the same everywhere: the
rig's muscle count, each value finite and within its muscle's range, kPa at this edge only.
"""

from __future__ import annotations

from core.params import RigParams
from core.pressure import PressureError, PressureLimits

__all__ = ["parse_pressure_vector"]


def parse_pressure_vector(text: str, rig: RigParams, flag: str, *,
                          allow_zero: bool = False) -> tuple[float, ...]:
    """"P1,P2,..." in kPa -> one pressure per muscle in Pa; ValueError naming ``flag``, the
    value and the rule otherwise. ``allow_zero``: the all-zero vector (the hanging arm) is
    acceptable (a sweep point), not only vectors with some pressure (a target)."""
    parts = text.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        raise ValueError(f"{flag}: {text!r} is not a comma-separated list of numbers "
                         "(kPa, one per muscle)") from None
    if len(values) != rig.n_muscles:
        raise ValueError(f"{flag}: {text!r} has {len(values)} values; rig '{rig.name}' has "
                         f"{rig.n_muscles} muscles ({', '.join(rig.muscle_names)})")
    try:
        pressures = PressureLimits.of(rig.max_pressures_pa).check(values, scale=1e3)
    except PressureError as exc:
        i = exc.index or 0
        raise ValueError(f"{flag}: {text!r}: muscle {i + 1} ({rig.muscles[i].name}) at "
                         f"{exc.value:g} kPa is outside [0, {exc.top:g}] kPa") from None
    if not allow_zero and not any(values):
        raise ValueError(f"{flag}: {text!r} is all zeros (the hanging arm is not a target)")
    return pressures
