"""Muscles around the backbone in the rig file (issue 38): angle_deg, the planar rigs
unchanged, a 3D rig refused by the planar tools with a message, and the bend directions a
rig's muscles leave out of reach stated when it loads."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest

from core.muscle_ring import largest_gap, load_rig3d, unreachable_bends
from core.params import RigError, load_rig, read_rig_tables, rig_from_dict
from core.rod3d import MuscleLayout3D

RIGS = Path(__file__).resolve().parents[2] / "rigs"


def _ring(angles_deg, spans=None) -> dict:
    raw = read_rig_tables(RIGS / "sim.toml")
    raw["muscles"] = [{"name": f"m{i + 1}", "angle_deg": a,
                       **({"span_start_m": spans[i][0], "span_end_m": spans[i][1]}
                          if spans else {})}
                      for i, a in enumerate(angles_deg)]
    return raw


def test_the_planar_rigs_read_as_before():
    for name in ("sim.toml", "sim_2section.toml", "hardware.toml"):
        rig = load_rig(RIGS / name)
        assert rig.planar and all(m.angle_rad is None for m in rig.muscles)
        assert rig.muscle_angles_rad == tuple(m.side * math.pi / 2 for m in rig.muscles)
        assert unreachable_bends(rig) == []


def test_a_planar_angle_agrees_with_its_side():
    raw = read_rig_tables(RIGS / "sim.toml")
    raw["muscles"][1]["angle_deg"] = -90.0  # muscle2, side -1: the same muscle
    rig = rig_from_dict(raw)
    assert rig.planar and rig.muscles[1].phi_rad == pytest.approx(-math.pi / 2)
    raw["muscles"][1]["angle_deg"] = 90.0  # says side +1 while side = -1
    with pytest.raises(RigError, match=r"muscles\[muscle2\]: angle 90 deg bends toward side "
                                       r"\+1, but side = -1"):
        rig_from_dict(raw)


@pytest.mark.parametrize("bad", ["north", float("nan"), True])
def test_a_bad_angle_is_refused_with_its_field(bad):
    raw = _ring([90, 210, 330])
    raw["muscles"][2]["angle_rad"] = bad
    del raw["muscles"][2]["angle_deg"]
    with pytest.raises(RigError, match=r"muscles\[2\]|m3"):
        rig_from_dict(raw)


def test_the_three_muscle_ring_is_a_3d_rig_the_planar_tools_refuse():
    with pytest.raises(RigError, match="a 3D rig .*muscle1 90 deg, muscle2 -150 deg, "
                                       "muscle3 -30 deg.*planar rigs only"):
        load_rig(RIGS / "sim_ring3.toml")
    rig = load_rig3d(RIGS / "sim_ring3.toml")
    assert not rig.planar and rig.n_muscles == 3
    # Sides taken from the angles (the planar side its bend leans to).
    assert [m.side for m in rig.muscles] == [1, -1, -1]
    layout = MuscleLayout3D.from_rig(rig)
    assert layout.angles_rad == pytest.approx(
        (math.pi / 2, math.radians(-150), math.radians(-30)))
    assert unreachable_bends(rig) == []  # 120 deg apart: every direction


def test_largest_gap_by_hand():
    assert largest_gap([0.0]) == (2 * math.pi, 0.0, 0.0)
    gap, lo, hi = largest_gap([0.0, math.pi / 2, math.pi])
    assert gap == pytest.approx(math.pi) and lo == pytest.approx(math.pi) and hi == 0.0
    gap, _, _ = largest_gap([math.radians(a) for a in (0, 90, 180, 270)])
    assert gap == pytest.approx(math.pi / 2)


def test_directions_left_out_are_stated_when_the_rig_loads(tmp_path, caplog):
    # Three muscles on a half ring: bends into the other half are out of reach.
    rig = rig_from_dict(_ring([0, 90, 180]))
    (note,) = unreachable_bends(rig)
    assert "s in [0, 0.3] m" in note and "m1, m2, m3" in note
    assert "between 180 and 0 deg" in note and "180 deg gap" in note
    # Two sections of two neighbouring muscles each: each section's own gap, and where.
    rig = rig_from_dict(_ring([0, 90, 180, 270],
                              spans=[(0, 0.15), (0, 0.15), (0.15, 0.3), (0.15, 0.3)]))
    notes = unreachable_bends(rig)
    assert len(notes) == 2 and "s in [0, 0.15] m" in notes[0] and "m1, m2" in notes[0]
    assert "between 90 and 0 deg" in notes[0] and "270 deg gap" in notes[0]
    assert "s in [0.15, 0.3] m" in notes[1] and "m3, m4" in notes[1]
    # Said at load (a log line per note), not only on request.
    path = tmp_path / "half.toml"
    text = (RIGS / "sim_ring3.toml").read_text().replace("angle_deg = 210.0",
                                                         "angle_deg = 100.0")
    path.write_text(text.replace("angle_deg = 330.0", "angle_deg = 110.0"))
    with caplog.at_level(logging.WARNING, logger="softarm.rig"):
        load_rig3d(path)
    assert "out of reach" in caplog.text and "sim-ring3" in caplog.text


def test_a_muscle_alone_on_its_stretch_bends_one_way():
    rig = rig_from_dict(_ring([0, 120, 240, 60], spans=[(0, 0.3)] * 3 + [(0.1, 0.2)]))
    assert unreachable_bends(rig) == []  # the ring covers every stretch
    rig = rig_from_dict(_ring([0, 120, 240], spans=[(0, 0.1), (0, 0.2), (0, 0.2)]))
    notes = unreachable_bends(rig)
    assert any("s in [0.1, 0.2] m" in n and "m2, m3" in n for n in notes), notes
    assert any("s in [0.2, 0.3] m: no muscle acts" in n for n in notes), notes

