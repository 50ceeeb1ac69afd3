"""Moving targets (core/trajectory.py), the tracking summary (core/tracking.py) and the
tracking procedure (core/procedure.py) on their own and in lock-step with the chain plant."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest

from core.controller import QPController, reduced_oracle
from core.estimation import truth_estimate
from core.experiments import PD_GAINS, TrackingOptions, TrialSpec, plant_trajectory, run_tracking
from core.loop import target_from_pressures
from core.procedure import TrackingProcedure
from core.tracking import tracking_summary
from core.trajectory import check_trajectory, periodic_between, posture_sequence

A, B = (10e3, 0.0), (0.0, 10e3)


@pytest.fixture(scope="module")
def swing(statics):
    return periodic_between(statics, A, B, 0.2, 10.0, grid=statics.model.grid)


def _fd(traj, t, h=1e-4):
    a, b = traj.at(t - h), traj.at(t + h)
    return ((b.theta_grid_rad - a.theta_grid_rad) / (2 * h),
            (b.theta_markers_rad - a.theta_markers_rad) / (2 * h))


@pytest.mark.parametrize("t", [0.3, 1.1, 1.9, 2.6, 3.7, 4.4])
def test_periodic_rate_matches_finite_differences(swing, t):
    s = swing.at(t)
    fd_grid, fd_markers = _fd(swing, t)
    scale = np.max(np.abs(fd_grid))
    assert scale > 0.05  # the target does move here (at 0 and 2.5 s it turns)
    np.testing.assert_allclose(s.rate_grid_rad_s, fd_grid, atol=1e-5 * scale + 1e-7)
    np.testing.assert_allclose(s.rate_markers_rad_s, fd_markers, atol=1e-5 * scale + 1e-7)


def test_periodic_shape_is_the_static_shape_at_p_of_t(swing, statics):
    for t in (0.0, 0.37, 1.25, 2.5, 3.1, 5.0):
        s = swing.at(t)
        u = 0.5 * (1 - np.cos(2 * np.pi * 0.2 * t))
        p = np.array(A) + (np.array(B) - np.array(A)) * u
        np.testing.assert_allclose(s.pressures_pa, p, atol=1e-6)
        exact = target_from_pressures(statics, tuple(p))
        # Between the table's knots the spline is within 1e-3 rad of the statics.
        np.testing.assert_allclose(s.theta_grid_rad, exact.theta_grid_rad, atol=1e-3)
        np.testing.assert_allclose(s.theta_markers_rad, exact.theta_markers_rad, atol=1e-3)
    # It starts at A's shape at rest and is at B's shape half a cycle later.
    assert np.max(np.abs(swing.at(0.0).rate_grid_rad_s)) < 1e-9
    np.testing.assert_allclose(swing.at(2.5).theta_markers_rad,
                               target_from_pressures(statics, B).theta_markers_rad, atol=1e-9)


def test_trajectory_pickles_and_describes_itself(swing):
    again = pickle.loads(pickle.dumps(swing))
    np.testing.assert_array_equal(again.at(1.3).theta_grid_rad, swing.at(1.3).theta_grid_rad)
    spec = json.loads(json.dumps(swing.spec()))
    assert spec["kind"] == "periodic" and spec["frequency_hz"] == 0.2
    assert spec["pressures_a_pa"] == [10e3, 0.0] and spec["duration_s"] == 10.0
    assert swing.cycle_s == pytest.approx(5.0) and swing.duration_s == 10.0
    assert swing.at(1.0).as_target().source == "trajectory"


def test_posture_sequence_holds_then_moves_smoothly(statics):
    grid = statics.model.grid
    shapes = [target_from_pressures(statics, p) for p in (A, (0.0, 0.0), B)]
    seq = posture_sequence(shapes, [1.0, 0.5, 2.0], [2.0, 1.0], None, grid=grid)
    assert seq.kind == "sequence" and seq.duration_s == pytest.approx(6.5)
    assert seq.cycle_s == pytest.approx(6.5)
    hold = seq.at(0.5)
    np.testing.assert_allclose(hold.theta_grid_rad, shapes[0].theta_grid_rad)
    assert not np.any(hold.rate_grid_rad_s)
    np.testing.assert_allclose(seq.at(3.2).theta_markers_rad, shapes[1].theta_markers_rad)
    np.testing.assert_allclose(seq.at(99.0).theta_markers_rad, shapes[2].theta_markers_rad)
    for t in (1.3, 2.0, 2.7, 3.8, 4.2):  # inside the transitions
        fd_grid, fd_markers = _fd(seq, t)
        assert np.max(np.abs(fd_grid)) > 0.01
        np.testing.assert_allclose(seq.at(t).rate_grid_rad_s, fd_grid, atol=1e-5)
        np.testing.assert_allclose(seq.at(t).rate_markers_rad_s, fd_markers, atol=1e-5)
    mid = seq.at(2.0)  # halfway through the first transition
    np.testing.assert_allclose(mid.pressures_pa, (5e3, 0.0), atol=1e-6)
    # With the statics, a transition passes through the static shapes at the interpolated
    # pressures (the linear blend of curled and straight is not one).
    via = posture_sequence(shapes, [1.0, 0.5, 2.0], [2.0, 1.0], None, grid=grid,
                           statics=statics)
    np.testing.assert_allclose(via.at(2.0).theta_markers_rad,
                               target_from_pressures(statics, (5e3, 0.0)).theta_markers_rad,
                               atol=1e-9)
    assert np.max(np.abs(mid.theta_markers_rad - via.at(2.0).theta_markers_rad)) > 0.1
    np.testing.assert_allclose(via.at(3.2).theta_markers_rad, shapes[1].theta_markers_rad,
                               atol=1e-9)
    for t in (1.3, 2.7, 4.2):
        fd_grid, _ = _fd(via, t)
        np.testing.assert_allclose(via.at(t).rate_grid_rad_s, fd_grid, atol=1e-4)
    assert via.spec()["interpolation"] == "statics"
    no_pressures = dataclasses.replace(shapes[1], pressures_pa=None)
    seq2 = posture_sequence([shapes[0], no_pressures], 1.0, 1.0, 4.0, grid=grid)
    assert seq2.at(1.5).pressures_pa is None and seq2.duration_s == 4.0


@pytest.mark.parametrize("kwargs, field", [
    ({"pressures_pa": [A, (40e3, 0.0)], "frequency_hz": 0.1}, "pressures_pa[1]"),
    ({"pressures_pa": [A, (-1.0, 0.0)], "frequency_hz": 0.1}, "pressures_pa[1]"),
    ({"pressures_pa": [A, (1e3, 0.0, 0.0)], "frequency_hz": 0.1}, "pressures_pa[1]"),
    ({"pressures_pa": [A], "frequency_hz": 0.1}, "shapes"),
    ({"pressures_pa": [A, A], "frequency_hz": 0.1}, "shapes"),
    ({"pressures_pa": [A, B], "frequency_hz": 0.0}, "frequency_hz"),
    ({"pressures_pa": [A, B], "frequency_hz": -0.2}, "frequency_hz"),
    ({"pressures_pa": [A, B], "frequency_hz": 4.0}, "frequency_hz"),  # pi*4*10 kPa > 100 kPa/s
    ({"pressures_pa": [A, B], "frequency_hz": 0.1, "duration_s": 0.0}, "duration_s"),
    ({"pressures_pa": [A, B], "hold_s": [1.0, -1.0], "transition_s": 1.0}, "hold_s"),
    ({"pressures_pa": [A, B], "hold_s": 1.0, "transition_s": 0.0}, "transition_s"),
    ({"pressures_pa": [A, B], "hold_s": 1.0, "transition_s": 0.1}, "transition_s[0]"),
])
def test_every_refusal_names_its_field(rig, kwargs, field):
    with pytest.raises(ValueError) as err:
        check_trajectory(rig, rig.controller, **kwargs)
    assert str(err.value).startswith(field + ":"), str(err.value)


def test_what_the_rig_can_do_is_accepted(rig):
    check_trajectory(rig, rig.controller, pressures_pa=[A, B], frequency_hz=0.5, duration_s=4)
    check_trajectory(rig, rig.controller, pressures_pa=[A, B, A], hold_s=1.0,
                     transition_s=[1.0, 2.0])
    check_trajectory(rig, None, shapes=3, hold_s=1.0, transition_s=1.0)  # marker postures


def test_the_lag_recovers_a_known_shift():
    t = np.arange(0, 20, 1 / 30)
    f, shift = 0.2, 0.37
    s = np.linspace(0.2, 1.0, 10)
    target = np.outer(np.sin(2 * np.pi * f * t), s)
    meas = 0.9 * np.outer(np.sin(2 * np.pi * f * (t - shift)), s)
    err = np.linalg.norm(meas - target, axis=1)
    summary = tracking_summary(t, err, meas, target, cycle_s=1 / f)
    assert summary.lag_s == pytest.approx(shift, abs=0.01)
    assert summary.rms_error_after_first_cycle == pytest.approx(
        np.sqrt(np.mean(err[t >= 5.0] ** 2)))
    assert summary.worst_error == pytest.approx(err[t >= 5.0].max())
    assert tracking_summary(t, err, target, target, cycle_s=5.0).lag_s == pytest.approx(
        0.0, abs=1e-3)
    ahead = 0.9 * np.outer(np.sin(2 * np.pi * f * (t + 0.2)), s)
    assert tracking_summary(t, err, ahead, target, cycle_s=5.0).lag_s == pytest.approx(
        -0.2, abs=0.01)
    json.dumps(summary.to_json())


def test_tracking_ends_by_duration_and_emits_the_target_per_period(rig, statics):
    grid = statics.model.grid
    traj = periodic_between(statics, A, B, 0.5, 1.0, grid=grid)
    ctrl = QPController(rig)
    proc = TrackingProcedure(ctrl, traj, lead_s=0.0)
    # The arm is held exactly at the target each period: error 0, far below the stopping
    # error, and still the procedure runs to its duration.
    k, dt = 0, 1 / 30
    while True:
        t = k * dt
        now = traj.at(t)
        est = truth_estimate(grid, now.theta_grid_rad, t)
        d = proc.step(est, t)
        if d.done:
            break
        assert d.target is not None and d.target.t_s == pytest.approx(t)
        np.testing.assert_allclose(d.target.theta_markers_rad, now.theta_markers_rad)
        assert d.output.error_norm < 1e-2
        k += 1
    assert d.outcome.status == "completed" and k == 30
    assert proc.summary().worst_error < 1e-2


def test_a_control_step_fault_is_returned_with_the_target(rig, statics):
    from core.estimation import StateEstimate

    traj = periodic_between(statics, A, B, 0.5, 2.0, grid=statics.model.grid)
    proc = TrackingProcedure(QPController(rig), traj)
    d = proc.step(StateEstimate.invalid("too few markers: 3 of 10", 3, 0.5), 0.5)
    assert d.fault == "too few markers: 3 of 10" and not d.done
    assert d.target.t_s == 0.5
    assert np.all(d.command_pa == QPController(rig).safe_pressures())


@pytest.mark.parametrize("mode", ["p", "pd"])
def test_a_slow_swing_is_tracked_within_the_stopping_error(rig, mode):
    # 0.02 Hz: half a cycle (10 kPa on muscle 1 to 10 kPa on muscle 2) in 25 s. After the start
    # from rest the error stays below the posture stopping error all the way (measured: worst
    # 0.06-0.07 on seeds 0-2 in both forms, against 0.15).
    traj = plant_trajectory(rig, A, B, 0.02, 25.0)
    config = dataclasses.replace(rig.controller, mode=mode, **(PD_GAINS if mode == "pd" else {}))
    res = run_tracking(rig, traj, TrialSpec(seed=2), config, TrackingOptions())
    assert not res.faults
    after = res.t_s >= 5.0
    assert np.nanmax(res.error[after]) < rig.controller.stop_error
    # It did move: the tip went from one side to the other.
    assert res.theta_markers_rad[-1, -1] < -0.5 < 0.5 < res.theta_markers_rad[150, -1]


def test_the_feedforward_term_is_solved_exactly_and_pulls_toward_its_pressures(rig, statics):
    ctrl = QPController(rig)
    theta = statics.solve((3e3, 0.0)).theta
    target = statics.solve((10e3, 0.0)).theta
    ff = np.array([12e3, 4e3])
    prob = ctrl.problem(theta, target, feedforward_pa=ff, feedforward_weight=1.0)
    assert prob.mu_ff > 0
    res = ctrl.solve(theta, target, feedforward_pa=ff, feedforward_weight=1.0)
    p_oracle, _ = reduced_oracle(prob)
    np.testing.assert_allclose(res.pressures_pa, ctrl.command_pressures(
        p_oracle * prob.p_max_pa), atol=30.0)
    strong = QPController(rig).solve(theta, target, feedforward_pa=ff, feedforward_weight=1e4)
    np.testing.assert_allclose(strong.pressures_pa, ff, atol=100.0)
    plain = QPController(rig).solve(theta, target)
    assert abs(plain.pressures_pa[1]) < 1.0 < res.pressures_pa[1]


def test_the_pd_form_uses_the_target_rate(rig, statics):
    cfg = dataclasses.replace(rig.controller, mode="pd")
    ctrl = QPController(rig, cfg)
    theta = statics.solve((5e3, 0.0)).theta
    omega = np.linspace(0.0, 0.5, theta.size)
    still = ctrl.problem(theta, theta, omega)
    moving = ctrl.problem(theta, theta, omega, omega_target=omega)
    assert np.max(np.abs(still.e)) > 0.1  # e_w = omega: the arm moves, the target does not
    np.testing.assert_allclose(moving.e, 0.0, atol=1e-12)  # the arm moves with its target
    p_form = QPController(rig).problem(theta, theta, omega_target=omega)
    np.testing.assert_allclose(p_form.e, QPController(rig).problem(theta, theta).e)
