"""The one closed-loop procedure (core/procedure.py): its rules on their own, and the same
trial through the experiments' lock-step driver and through the server's loop."""

from __future__ import annotations

import numpy as np
import pytest

from core.calibration import CalibrationSpec
from core.controller import QPController
from core.estimation import StateEstimate
from core.experiments import TrialSpec, plant_target, run_trial
from core.procedure import ConvergenceRule, SettlingRule, SweepProcedure, TrialProcedure
from tests.helpers.server_harness import LiveServer

DT = 1.0 / 30.0


def test_convergence_needs_the_error_held_below_for_hold_s():
    rule = ConvergenceRule(stop_error=0.15, hold_s=0.5)
    errors = [0.5, 0.1, 0.1, 0.2] + [0.1] * 16
    held_at = None
    for k, e in enumerate(errors):
        rule.update(e, k * DT)
        if held_at is None and rule.held(k * DT):
            held_at = k
    # The run below that counts starts at k = 4 (k = 3 broke the first run); 0.5 s later is
    # k = 19 (15 periods of 1/30 s).
    assert rule.below_since == pytest.approx(4 * DT)
    assert held_at == 19 and rule.converged_at == pytest.approx(4 * DT)
    rule.update(float("nan"), 20 * DT)  # an error that is not a number never counts as below
    assert rule.below_since is None and not rule.held(20 * DT)


def test_settling_compares_window_halves_not_frames():
    rng = np.random.default_rng(0)
    rule = SettlingRule(window=30, tolerance_rad=1.5e-3)
    still = [rule.update(0.2 + rng.normal(0, 2e-3, 10)) for _ in range(30)]
    assert not any(still[:29]) and still[29]  # 2 mrad frame noise, means within 1.5 mrad
    rule.reset()
    drifting = [rule.update(np.full(10, 0.01 * k)) for k in range(60)]
    assert not any(drifting)


def test_trial_procedure_holds_without_a_frame_and_times_out(rig, statics):
    ctrl = QPController(rig)
    target = plant_target(rig, (10e3, 0.0))
    proc = TrialProcedure(ctrl, target, timeout_s=1.0, hold_s=0.5)
    first = proc.step(None, 0.0)
    assert first.outcome is None and np.all(first.command_pa == ctrl.safe_pressures())
    bad = proc.step(StateEstimate.invalid("too few markers: 3 of 10", 3, 0.0), DT)
    assert bad.fault == "too few markers: 3 of 10"
    end = proc.step(None, 1.0)
    assert end.outcome.status == "timeout" and "1 s" in end.outcome.reason


def test_sweep_procedure_aborts_a_point_that_never_settles():
    spec = CalibrationSpec(settle_timeout_s=1.0)
    proc = SweepProcedure([(1e3, 0.0), (2e3, 0.0)], spec, DT)
    rng = np.random.default_rng(1)
    assert proc.step(None, 0.0).command_pa.tolist() == [1e3, 0.0]
    for k in range(1, 100):
        est = StateEstimate(True, None, 10, k * DT, rng.normal(0.0, 0.1, 10))
        d = proc.step(est, k * DT)
        if d.done:
            break
    assert d.outcome.status == "aborted" and "did not settle within 1 s" in d.outcome.reason
    assert 30 <= k <= 32 and d.command_pa is None


@pytest.mark.slow
def test_same_trial_same_outcome_through_experiments_and_server(tmp_path, rig):
    """Noise-free truth state and an unperturbed plant on both paths (the server's sim plant
    is the rig file's, and its noise stream has been drawn from while it idled before the
    trial); the server's loop steps the plant before it observes, so its times run one
    period behind the experiments' at most."""
    # 30 kPa: its error stays below 0.12 once under 0.15. At 20 kPa the less damped BDF2 plant
    # (issue 12) swings back to 0.146-0.188 after first crossing 0.15, so the one-period shift
    # between the two paths moved the start of the hold by several periods.
    target = plant_target(rig, (30e3, 0.0))
    spec = TrialSpec(duration_s=10.0, noise_rad=0.0, perturbation=0.0, hold_s=0.5, seed=3)
    res = run_trial(rig, target, spec)
    assert res.converged
    # The in-process sim: lock-step with the loop's periods, as the experiments are.
    with LiveServer(tmp_path, state_source="truth", truth_noise_rad=0.0, seed=3,
                    sim_speed=8.0, hold_s=0.5, twin=False) as srv:
        tid = srv.start_trial(target={"from_pressure_kpa": [30.0, 0.0]}, timeout_s=10.0)
        row = srv.wait_trial_end(tid, 30.0)
    assert row["status"] == "converged"
    # Within one ring of the error: with issue 21's QP at lambda = 1e-2 the error rings at ~5 Hz
    # as it first crosses 0.15 (0.07, 0.47, 0.58, 0.44, 0.15, 0.19, 0.46, 0.60, ... on this
    # trial, measured), so the server's one-period lag can move the held crossing by a ring
    # (0.3 s; issue 21 is open on it). Before that QP the two agreed within a period.
    assert row["time_to_converge_s"] == pytest.approx(res.time_to_converge_s, abs=0.35)
    assert row["final_error"] < rig.controller.stop_error


def test_a_trial_does_not_converge_while_the_camera_is_silent(rig):
    """Below the stopping error, then no frames: the hold runs out with no data, and the trial
    is not called converged until a fresh frame says so (the server's silence fault comes
    first when the camera stays silent)."""
    from core.estimation import truth_estimate

    target = plant_target(rig, (10e3, 0.0))
    controller = QPController(rig)
    grid = controller.model.grid
    proc = TrialProcedure(controller, target, timeout_s=60.0, hold_s=0.5)
    rng = np.random.default_rng(0)

    def at_target(t: float):
        return truth_estimate(grid, target.theta_grid_rad, t, rng, 0.0, model_grid=grid)

    assert proc.step(at_target(0.0), 0.0).outcome is None  # below the error from now on
    for k in range(1, 60):  # 2 s of silence at 30 Hz: well past the 0.5 s hold
        assert proc.step(None, k / 30).outcome is None, k
    assert proc.step(at_target(2.0), 2.0).outcome.status == "converged"
