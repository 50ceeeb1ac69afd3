"""Rig files: defaults, unit aliases, and refusal of bad values with a message naming the key."""

from __future__ import annotations

import math

import pytest

from core.params import DEFAULT_RIG_PATH, RigError, RigParams, load_rig, rig_to_dict

BASE = DEFAULT_RIG_PATH.read_text()


def _write(tmp_path, text):
    p = tmp_path / "rig.toml"
    p.write_text(text)
    return p


def test_default_rig_is_table_1(rig):
    assert rig.kind == "sim"
    assert rig.rod.density_kg_m3 == 1070.0
    assert rig.rod.youngs_modulus_pa == 90e3
    assert rig.rod.area_m2 == pytest.approx(1.68e-4)
    assert rig.rod.second_moment_m4 == pytest.approx(1.2e-9)
    assert rig.rod.length_m == 0.3
    assert rig.muscles[0].offset_m == 0.018
    assert rig.muscles[0].braid_angle_rad == pytest.approx(math.radians(45))
    assert rig.muscles[0].max_pressure_pa == pytest.approx(30e3)
    assert len(rig.grid.marker_s_m) == 10


def test_rig_file_equals_dataclass_defaults(rig):
    assert rig_to_dict(rig)["rod"] == rig_to_dict(RigParams())["rod"]


def test_muscle_coefficients_at_45_degrees(rig):
    m = rig.muscles[0]
    assert m.coefficient_a == pytest.approx(3.0)
    assert m.coefficient_b == pytest.approx(2.0)
    assert m.max_contraction == pytest.approx(1 - math.sqrt(2 / 3))


@pytest.mark.parametrize(
    ("old", "new", "needle"),
    [
        ("length_m = 0.3", "length_m = 0.3\ncolour = 'red'", "rod.colour: unknown key"),
        ("length_m = 0.3", "length_m = -0.3", "rod.length_m must be a positive"),
        ("youngs_modulus_pa = 90e3", "youngs_modulus_pa = 0", "rod.youngs_modulus_pa"),
        ("marker_s_m = [0.03,", "marker_s_m = [-0.01,", "outside [0, L"),
        ("braid_angle_deg = 45.0", "braid_angle_deg = 60.0", "makes the muscle push"),
        ('name = "muscle2"\n', "", "muscles[1].name: missing required value"),
        ("n_nodes = 30", "n_nodes = 2", "grid.n_nodes"),
        ("max_pressure_kpa = 30.0\n\n[[muscles]]", "max_pressure_kpa = nan\n\n[[muscles]]",
         "max_pressure_pa"),
    ],
)
def test_bad_rig_files_are_refused_naming_the_key(tmp_path, old, new, needle):
    assert old in BASE
    with pytest.raises(RigError) as err:
        load_rig(_write(tmp_path, BASE.replace(old, new, 1)))
    assert needle in str(err.value)


def test_unit_aliases_convert_at_the_edge(tmp_path):
    text = BASE.replace("clamp_angle_deg = 0.0", "clamp_angle_deg = 10.0")
    rig = load_rig(_write(tmp_path, text))
    assert rig.rod.clamp_angle_rad == pytest.approx(math.radians(10))
    assert rig.regulator.slew_rate_pa_s == pytest.approx(100e3)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(RigError, match="cannot read"):
        load_rig(tmp_path / "nope.toml")
    with pytest.raises(RigError, match="not valid TOML"):
        load_rig(_write(tmp_path, "kind = "))


def test_per_unit_rates_convert_the_other_way(tmp_path):
    text = BASE.replace('kind = "sim"\n\n[controller]', 'kind = "sim"\npwm_per_kpa = [8.5, 8.5]\n\n'
                        '[controller]')
    assert text != BASE
    rig = load_rig(_write(tmp_path, text))
    assert rig.board.pwm_per_pa == pytest.approx((8.5e-3, 8.5e-3))


def test_a_controller_maximum_above_a_channel_limit_is_refused(tmp_path):
    """One pressure limit per channel: min(muscle, regulator). A regulator below the
    controller's maximum used to pass (only the muscles were checked), so the QP commanded
    above the board's limit and the loop faulted; the rig now refuses it, naming the cause."""
    text = BASE.replace("sensor_noise_kpa = 0.05\nmax_pressure_kpa = 30.0",
                        "sensor_noise_kpa = 0.05\nmax_pressure_kpa = 20.0", 1)
    assert text != BASE
    with pytest.raises(RigError, match=r"channel 1's limit of 20 kPa \(regulator"):
        load_rig(_write(tmp_path, text))
    # With the controller at the regulator's limit the rig loads and every consumer reads
    # the same per-channel limit.
    head, _, controller = text.partition("[controller]\n")
    rig = load_rig(_write(tmp_path, head + "[controller]\n" + controller.replace(
        "max_pressure_kpa = 30.0", "max_pressure_kpa = 20.0", 1)))
    assert rig.max_pressures_pa == (20e3, 20e3)
    import numpy as np

    from core.controller import QPController
    from core.devices.sim_board import SimBoard
    from core.plant import Plant
    assert list(QPController(rig).p_max_command_pa) == [20e3, 20e3]
    assert SimBoard(rig, lambda: np.zeros(2)).max_pressures_pa == (20e3, 20e3)
    assert list(Plant(rig).regulators.max_pa) == [20e3, 20e3]


@pytest.mark.parametrize("field", ["shear_stiffness_scale", "stretch_stiffness_scale"])
def test_the_cosserat_stiffness_scales_are_positive_rig_fields(field):
    from core.params import PlantParams, rig_from_dict

    assert getattr(PlantParams(), field) == 100.0  # the Kirchhoff default (docs/model.md)
    with pytest.raises(RigError, match=f"plant.{field}"):
        PlantParams(**{field: 0.0})
    assert getattr(rig_from_dict({"plant": {field: 3.0}}).plant, field) == 3.0
