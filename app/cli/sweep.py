"""Experiment axes from the command line: ``--sweep SECTION.FIELD=V1,V2,...``.

SECTION is a rig-file table (``rod``, ``plant``, ``regulator``, ``camera``, ``controller``, …,
``muscles`` for both muscles at once) or ``trial`` for the simulated trial's own settings
(``core.experiments.TrialSpec``: ``rate_hz``, ``noise_rad``, ``delay_s``, …). FIELD is a field
of it in SI units, or its ``_kpa``/``_deg`` edge-unit twin as in a rig file. Several ``--sweep``
options make a grid (their Cartesian product, in the order given). Every value is checked at
parse time by building the rig (or trial spec) it makes, so a bad name or value is one line.

``rod.*`` changes the arm and the controller's model alike; ``plant.*`` scales only the
simulated plant (model error, as in the robustness table); ``controller.*`` only the QP.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass
from typing import Any

from core.experiments import TrialSpec
from core.params import RigError, RigParams, rig_from_dict, rig_to_dict

__all__ = ["Axis", "SweepPoint", "parse_axis", "grid", "apply_point"]

_UNIT_SUFFIXES = {"_kpa": "_pa", "_deg": "_rad"}


@dataclass(frozen=True)
class Axis:
    """One swept field: ``section.field`` and its values (parsed to the field's type)."""

    section: str
    field: str
    values: tuple[Any, ...]

    @property
    def name(self) -> str:
        return f"{self.section}.{self.field}"


@dataclass(frozen=True)
class SweepPoint:
    """One point of the grid: ``(axis name, value)`` pairs, in axis order."""

    values: tuple[tuple[str, Any], ...] = ()

    def as_dict(self) -> dict[str, Any]:
        return dict(self.values)

    def label(self) -> str:
        return ", ".join(f"{k}={_fmt(v)}" for k, v in self.values)


def _fmt(v: Any) -> str:
    return format(v, "g") if isinstance(v, float) else str(v)


def _field_type(section: str, name: str, rig: RigParams) -> str:
    """The annotation of ``section.name`` (SI name), or RigError naming the known fields."""
    if section == "trial":
        known = {f.name: f.type for f in dataclasses.fields(TrialSpec)}
    else:
        obj = rig.muscles[0] if section == "muscles" else getattr(rig, section, None)
        if obj is None or not dataclasses.is_dataclass(obj):
            sections = sorted([f.name for f in dataclasses.fields(rig)
                               if dataclasses.is_dataclass(getattr(rig, f.name))]
                              + ["muscles", "trial"])
            raise RigError(f"--sweep {section}.{name}: unknown section {section!r} "
                           f"(known: {', '.join(sections)})")
        known = {f.name: f.type for f in dataclasses.fields(obj)}
    si = name
    for edge, si_suffix in _UNIT_SUFFIXES.items():
        if name.endswith(edge) and name.removesuffix(edge) + si_suffix in known:
            si = name.removesuffix(edge) + si_suffix
    if si not in known:
        raise RigError(f"--sweep {section}.{name}: unknown field "
                       f"(known: {', '.join(sorted(known))})")
    return str(known[si])


def _parse_value(text: str, kind: str, where: str) -> Any:
    text = text.strip()
    if kind in ("float", "int"):
        try:
            value = float(text)
        except ValueError:
            raise RigError(f"--sweep {where}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise RigError(f"--sweep {where}: {text!r} is not finite")
        if kind == "int":
            if value != int(value):
                raise RigError(f"--sweep {where}: {text!r} is not a whole number")
            return int(value)
        return value
    if kind == "bool":
        if text.lower() not in ("true", "false"):
            raise RigError(f"--sweep {where}: {text!r} is not true or false")
        return text.lower() == "true"
    if kind == "str":
        if not text:
            raise RigError(f"--sweep {where}: empty value")
        return text
    raise RigError(f"--sweep {where}: a field of type {kind} cannot be swept")


def parse_axis(text: str, rig: RigParams, spec: TrialSpec) -> Axis:
    """``"rod.youngs_modulus_pa=63e3,90e3"`` -> Axis, every value checked against ``rig``."""
    name, sep, values = text.partition("=")
    section, dot, fname = name.strip().partition(".")
    if not sep or not dot or not section or not fname or not values.strip():
        raise RigError(f"--sweep {text!r}: expected SECTION.FIELD=V1,V2,... "
                       "(e.g. controller.gain_lower_bound=1e4,1e5)")
    kind = _field_type(section, fname, rig)
    if fname.endswith(tuple(_UNIT_SUFFIXES)):
        kind = "float"
    parsed = tuple(_parse_value(v, kind, f"{section}.{fname}") for v in values.split(","))
    if len(set(parsed)) != len(parsed):
        raise RigError(f"--sweep {section}.{fname}: a value is given twice")
    axis = Axis(section, fname, parsed)
    for v in parsed:  # each value must make a valid rig / trial on its own
        apply_point(rig, spec, SweepPoint(((axis.name, v),)))
    return axis


def grid(axes: list[Axis]) -> list[SweepPoint]:
    """The Cartesian product of the axes (one empty point without axes)."""
    names = [a.name for a in axes]
    if len(set(names)) != len(names):
        raise RigError("--sweep: the same field is swept twice")
    return [SweepPoint(tuple(zip(names, combo, strict=True)))
            for combo in itertools.product(*(a.values for a in axes))]


def apply_point(rig: RigParams, spec: TrialSpec, point: SweepPoint
                ) -> tuple[RigParams, TrialSpec]:
    """The rig and trial spec at ``point`` (validated like a rig file; RigError if not)."""
    if not point.values:
        return rig, spec
    tables = rig_to_dict(rig)
    trial_updates: dict[str, Any] = {}
    for name, value in point.values:
        section, fname = name.split(".", 1)
        if section == "trial":
            trial_updates[fname] = value
            continue
        targets = tables["muscles"] if section == "muscles" else [tables[section]]
        for table in targets:
            for edge, si_suffix in _UNIT_SUFFIXES.items():
                if fname.endswith(edge):
                    table.pop(fname.removesuffix(edge) + si_suffix, None)
            table[fname] = value
    try:
        new_rig = rig_from_dict(tables)
        new_spec = dataclasses.replace(spec, **trial_updates) if trial_updates else spec
    except (TypeError, ValueError) as exc:
        raise RigError(f"--sweep {point.label()}: {exc}") from exc
    return new_rig, new_spec
