"""Model calibration (core/calibration.py, app/cli/calibrate.py; issue 8).

The sim plant is deliberately mis-specified (rig.plant's scales: E +40 %, muscle force -25 %,
clamp +3 deg) against the rig file's model; the fit must find the plant's values."""

from __future__ import annotations

import dataclasses
import math
import sqlite3
import tomllib

import numpy as np
import pytest

from app.cli import calibrate as cli_calibrate
from app.cli import main as softarm
from core.calibration import (
    CalibrationRefused,
    CalibrationSpec,
    SweepAborted,
    SweepData,
    apply_parameters,
    fit,
    run_sweep,
    settled_segments,
    split_calibration_table,
    truth_source,
)
from core.params import load_rig
from core.rig import build_rig
from core.statics import StaticsSolver

E_SCALE, F_SCALE, CLAMP = 1.4, 0.75, math.radians(3.0)
# A shorter sweep than the CLI's default (fewer points, same structure: each muscle alone from
# low to high pressure, then pairs) keeps the tests fast.
POINTS = [(0.0, 0.0), (1e3, 0.0), (3e3, 0.0), (10e3, 0.0), (25e3, 0.0), (0.0, 0.0),
          (0.0, 1e3), (0.0, 3e3), (0.0, 10e3), (0.0, 25e3), (8e3, 3e3), (3e3, 8e3)]


@pytest.fixture(scope="module")
def nominal():
    return load_rig()


@pytest.fixture(scope="module")
def misspecified(nominal):
    plant = dataclasses.replace(nominal.plant, youngs_modulus_scale=E_SCALE,
                                muscle_force_scale=F_SCALE, clamp_angle_offset_rad=CLAMP)
    return nominal.replace(plant=plant)


@pytest.fixture(scope="module")
def truth_data(misspecified):
    rig = build_rig(misspecified)
    return run_sweep(rig, truth_source(rig), POINTS)


def synthetic(rig, values, points, roll=0.0):
    """Marker angles of the statics with ``values`` applied, plus a roll offset."""
    solver = StaticsSolver(apply_parameters(rig, values))
    return np.array([solver.solve(p).theta_markers_rad for p in points]) + roll


def test_sweep_on_the_truth_path_recovers_the_plant(nominal, truth_data):
    assert truth_data.theta_markers_rad.shape == (len(POINTS), 10)
    assert np.all(truth_data.frames == CalibrationSpec().average_frames)
    res = fit(nominal, truth_data)
    v = res.values
    ej_true = nominal.rod.bending_stiffness_n_m2 * E_SCALE
    assert v["ej"] == pytest.approx(ej_true, rel=0.01)
    assert v["force_scale_1"] == pytest.approx(F_SCALE, rel=0.01)
    assert v["force_scale_2"] == pytest.approx(F_SCALE, rel=0.01)
    assert abs(v["clamp_angle"] - CLAMP) < math.radians(0.05)
    assert abs(v["camera_roll"]) < math.radians(0.05)
    assert v["dead_zone_1"] < 50.0 and v["dead_zone_2"] < 50.0
    # The uncalibrated model is degrees off; the calibrated one matches to the settling level.
    assert res.nominal_rms_rad > math.radians(2.0)
    assert res.rms_rad < math.radians(0.05)
    assert res.residual_per_marker_rad.shape == (10,)
    # The uncertainties are honest: the truth lies within a few sigma of the fit.
    assert abs(v["ej"] - ej_true) < 5 * res.uncertainty["ej"] + 1e-3 * ej_true
    assert res.rig.rod.youngs_modulus_pa == pytest.approx(90e3 * E_SCALE, rel=0.01)
    assert res.rig.muscles[0].force_scale == v["force_scale_1"]


def test_noisy_data_recovers_within_a_looser_bound(nominal):
    true = {"ej": nominal.rod.bending_stiffness_n_m2 * E_SCALE, "force_scale_1": F_SCALE,
            "force_scale_2": 0.9, "clamp_angle": CLAMP, "dead_zone_1": 400.0}
    roll = math.radians(2.0)
    clean = synthetic(nominal, true, POINTS, roll)
    rng = np.random.default_rng(3)
    noise = math.radians(0.3)
    data = SweepData.from_points(POINTS, clean + rng.normal(0.0, noise, clean.shape))
    res = fit(nominal, data)
    v, s = res.values, res.uncertainty
    assert v["ej"] == pytest.approx(true["ej"], rel=0.15)
    assert v["force_scale_1"] == pytest.approx(F_SCALE, rel=0.05)
    assert v["force_scale_2"] == pytest.approx(0.9, rel=0.05)
    assert abs(v["clamp_angle"] - CLAMP) < math.radians(0.5)
    assert abs(v["camera_roll"] - roll) < math.radians(0.3)
    assert abs(v["dead_zone_1"] - 400.0) < 300.0
    # The rms residual is the noise's, and the uncertainties cover the truth (4 sigma).
    assert res.rms_rad == pytest.approx(noise, rel=0.2)
    for name in ("ej", "force_scale_1", "force_scale_2", "clamp_angle", "camera_roll"):
        assert abs(v[name] - (true[name] if name != "camera_roll" else roll)) < 4 * s[name], name


def test_one_pressure_cannot_separate_stiffness_from_muscle_scale(nominal):
    points = [(10e3, 0.0)]
    data = SweepData.from_points(points, synthetic(nominal, {"force_scale_1": 0.8}, points))
    # All parameters: muscle 2 was never pressurised, so its parameters have no effect.
    with pytest.raises(CalibrationRefused, match="unidentifiable.*force_scale_2"):
        fit(nominal, data)
    # A muscle's force scale and its dead zone act as one product at a single pressure.
    with pytest.raises(CalibrationRefused, match="near singular"):
        fit(nominal, data, free=("force_scale_1", "dead_zone_1"))


def test_refuses_when_the_fit_is_no_better_than_the_uncalibrated_model(nominal):
    # The data are the nominal model itself: nothing to improve.
    data = SweepData.from_points(POINTS, synthetic(nominal, {}, POINTS))
    with pytest.raises(CalibrationRefused, match="not below the uncalibrated"):
        fit(nominal, data, free=("ej", "force_scale_1", "force_scale_2"))


def test_a_fault_mid_sweep_vents_and_returns_nothing(misspecified):
    rig = build_rig(misspecified)
    source = truth_source(rig)
    calls = {"n": 0}

    def faulting_source():
        calls["n"] += 1
        if calls["n"] == 40:  # during the second point's settling
            rig.board.inject_fault("overpressure")
        return source()

    with pytest.raises(SweepAborted, match="overpressure"):
        run_sweep(rig, faulting_source, POINTS)
    st = rig.board.status()
    assert not st.armed
    assert np.all(rig.board.commanded_pa == 0.0)


def test_an_estimate_that_stays_invalid_aborts_and_vents(misspecified):
    from core.estimation import StateEstimate

    rig = build_rig(misspecified)
    spec = CalibrationSpec(max_invalid_s=0.3)
    with pytest.raises(SweepAborted, match="invalid"):
        run_sweep(rig, lambda: StateEstimate.invalid("too few markers", 3, 0.0), POINTS, spec)
    assert not rig.board.status().armed


def test_a_shape_that_never_settles_times_out(misspecified):
    from core.estimation import StateEstimate

    rig = build_rig(misspecified)
    rng = np.random.default_rng(0)
    spec = CalibrationSpec(settle_timeout_s=2.0)

    def jittery():  # 5 deg of fresh noise every frame: never settled
        return StateEstimate(True, None, 10, 0.0, rng.normal(0.0, 0.1, 10))

    with pytest.raises(SweepAborted, match="did not settle"):
        run_sweep(rig, jittery, POINTS, spec)
    assert not rig.board.status().armed


def test_spec_validation_and_the_rig_file_table():
    with pytest.raises(ValueError, match="unknown parameter"):
        CalibrationSpec(free=("ej", "youngs"))
    with pytest.raises(ValueError, match="twice"):
        CalibrationSpec(free=("ej", "ej"))
    rest, spec = split_calibration_table({"kind": "sim", "calibration": {
        "free": ["ej", "clamp_angle"], "settle_tolerance_deg": 0.1}})
    assert rest == {"kind": "sim"}
    assert spec.free == ("ej", "clamp_angle")
    assert spec.settle_tolerance_rad == pytest.approx(math.radians(0.1))
    with pytest.raises(ValueError, match="unknown key"):
        split_calibration_table({"calibration": {"frees": ["ej"]}})


def test_settled_segments_from_samples():
    dt = 1 / 30
    t = np.arange(0, 12, dt)
    cmd = np.zeros((t.size, 2))
    cmd[t >= 4, 0] = 10e3
    cmd[t >= 8, 0] = 5e3
    target = np.where(t < 4, 0.0, np.where(t < 8, 1.0, 0.6))
    # The shape follows the command with a 0.3 s lag, plus a little noise; NaN rows are frames
    # where the estimate was invalid.
    theta = np.zeros((t.size, 10))
    x = 0.0
    for i in range(t.size):
        x += (target[i] - x) * dt / 0.3
        theta[i] = x * np.linspace(0.1, 1.0, 10)
    theta += np.random.default_rng(1).normal(0, 1e-4, theta.shape)
    theta[50] = np.nan
    segs = settled_segments(t, cmd, theta)
    assert len(segs) == 3
    assert np.allclose([s[0][0] for s in segs], [0.0, 10e3, 5e3])
    assert segs[1][1][-1] == pytest.approx(1.0, abs=1e-3)
    assert segs[2][1][-1] == pytest.approx(0.6, abs=1e-3)
    # A step every 0.5 s never holds long enough to settle.
    cmd2 = np.column_stack([(np.floor(t / 0.5) % 2) * 1e3, np.zeros_like(t)])
    assert settled_segments(t, cmd2, theta) == []
    with pytest.raises(ValueError, match="need t"):
        settled_segments(t, cmd[:-1], theta)


# -- CLI -----------------------------------------------------------------------------------


@pytest.mark.parametrize("argv, message", [
    (["--pressures-kpa", "5"], "has 2 muscles"),
    (["--pressures-kpa", "5,abc"], "not a comma-separated list"),
    (["--pressures-kpa", "50,0"], "outside"),
    (["--free", "ej", "bogus"], "unknown parameter"),
    (["--state", "guess", "--default-sweep"], "--state"),
    ([], "say what to fit: --default-sweep"),  # run bare, nothing moves
    (["--default-sweep", "--pressures-kpa", "5,0"], "exclude each other"),
    (["--from-trials", "1"], "needs --db"),
    (["--from-trials", "x", "--db", "{db}"], "not a trial id"),
    (["--from-trials", "1", "--db", "{tmp}/none.db"], "no such database"),
    (["--rig", "{tmp}/missing.toml"], "cannot read rig file"),
    (["--out", "{tmp}/nodir/out.toml", "--pressures-kpa", "5,0"], "no such directory"),
])
def test_cli_bad_arguments_exit_non_zero_with_one_line(tmp_path, capsys, argv, message):
    db = tmp_path / "empty.db"
    sqlite3.connect(db).close()
    argv = [a.format(tmp=tmp_path, db=db) for a in argv]
    assert softarm(["calibrate", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err


def test_cli_refusal_writes_nothing(tmp_path, capsys):
    out = tmp_path / "cal.toml"
    code = softarm(["calibrate", "--state", "truth", "--pressures-kpa", "10,0",
                               "--out", str(out)])
    assert code == cli_calibrate.EXIT_REFUSED
    err = capsys.readouterr().err.strip().splitlines()
    assert "refused: unidentifiable" in err[-1] and "nothing written" in err[-1]
    assert not out.exists()


def _trials_db(path, segments, trial_id=7):
    """A database made by the server's own schema (app/server/records/db.py, migrated to head),
    holding one
    trial whose samples hold each segment's pressures and shape for 4 s."""
    from sqlmodel import Session

    from app.server.records.db import Sample, Trial, open_database, vector_json

    engine = open_database(f"sqlite:///{path}")
    with Session(engine) as session:
        session.add(Trial(id=trial_id, name="recorded", status="completed", timeout_s=60.0,
                          hold_s=0.5, target_json="{}", controller_json="{}"))
        session.flush()  # the trial's row first: the samples' foreign key names it
        k = 0
        for p, theta in segments:
            for _ in range(120):  # 4 s at 30 Hz, settled throughout
                session.add(Sample(trial_id=trial_id, k=k, t_s=k / 30,
                                   command_pa_json=vector_json(p), markers_found=len(theta),
                                   theta_markers_json=vector_json(theta)))
                k += 1
        session.commit()
    engine.dispose()


def test_cli_from_trials_fits_and_writes_a_loadable_rig(tmp_path, capsys, nominal):
    true = {"ej": nominal.rod.bending_stiffness_n_m2 * E_SCALE, "force_scale_1": F_SCALE,
            "force_scale_2": F_SCALE, "clamp_angle": CLAMP}
    theta = synthetic(nominal, true, POINTS, math.radians(2.0))
    db = tmp_path / "lab.db"
    _trials_db(db, list(zip(POINTS, theta, strict=True)))
    out = tmp_path / "cal.toml"
    code = softarm(["calibrate", "--from-trials", "7", "--db", str(db),
                               "--free", "ej", "force_scale_1", "force_scale_2", "clamp_angle",
                               "camera_roll", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    cal = load_rig(out)
    assert cal.rod.youngs_modulus_pa == pytest.approx(90e3 * E_SCALE, rel=1e-3)
    assert cal.muscles[1].force_scale == pytest.approx(F_SCALE, rel=1e-3)
    assert cal.rod.clamp_angle_rad == pytest.approx(CLAMP, abs=1e-4)
    assert cal.camera.roll_rad == pytest.approx(math.radians(2.0), abs=1e-4)
    text = out.read_text()
    assert text.startswith("# Calibrated by `softarm calibrate` from trials 7")
    assert "residual per marker" in text
    # The SI keys replace the file's degree aliases (the loader refuses a key given twice).
    raw = tomllib.loads(text)
    assert "clamp_angle_deg" not in raw["rod"] and "roll_deg" not in raw["camera"]


def test_chords_are_tangents_on_an_arc_and_fit_like_angles(nominal):
    from core.calibration import chord_angles

    # Markers every 30 mm on a circle of curvature 8 /m starting downward: the chord from
    # marker i-1 to i+1 points along the tangent at marker i, theta = kappa s.
    s = np.asarray(nominal.grid.marker_s_m)
    kappa = 8.0
    pts = np.column_stack([(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa])
    assert np.allclose(chord_angles(pts), kappa * s[1:-1], atol=1e-12)
    true = {"ej": nominal.rod.bending_stiffness_n_m2 * E_SCALE, "force_scale_1": F_SCALE,
            "force_scale_2": F_SCALE, "clamp_angle": CLAMP}
    roll = math.radians(2.0)
    solver = StaticsSolver(apply_parameters(nominal, true))
    shapes = [solver.solve(p) for p in POINTS]
    sj = np.linspace(0.0, nominal.rod.length_m, nominal.grid.n_nodes + 1)
    chords = np.array([chord_angles(np.column_stack([np.interp(s, sj, sh.points_m[:, i])
                                                     for i in range(2)])) for sh in shapes])
    angles = np.array([sh.theta_markers_rad for sh in shapes]) + roll
    data = dataclasses.replace(SweepData.from_points(POINTS, angles), chord_rad=chords + roll)
    res = fit(nominal, data, free=("ej", "force_scale_1", "force_scale_2", "clamp_angle",
                                   "camera_roll"))
    assert res.observable == "chords" and res.residual_per_marker_rad.shape == (8,)
    assert res.values["ej"] == pytest.approx(true["ej"], rel=1e-3)
    assert res.values["clamp_angle"] == pytest.approx(CLAMP, abs=1e-4)
    assert res.values["camera_roll"] == pytest.approx(roll, abs=1e-4)
