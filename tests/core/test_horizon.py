"""The receding-horizon controller (issue 37, core/controllers/horizon.py and its QP,
core/controllers/lag_horizon.py): on a linear plant with the regulators' own first-order lag
(core.plant.lag_with_slew) the plan tracks a sinusoid to its known limit (zero at the
samples: the exact discretisation inverts the lag), far below the lag-free and the lead-only
laws, whose errors are their closed forms; the box and the slew band hold when they bind; bad
parameters are refused by name; the controller is selectable by name and runs a tracking trial
on the twin within its constraints."""

from __future__ import annotations

import numpy as np
import pytest

from core.controllers.api import ParamsError
from core.controllers.horizon import Horizon
from core.controllers.lag_horizon import LagHorizonPlanner, LagModel
from core.controllers.registry import available, choose, lookup
from core.controllers.tracking import tracking_procedure
from core.estimation import truth_estimate
from core.experiments import plant_trajectory
from core.plant import lag_with_slew
from core.plants import make_plant

TAU, DT = 0.15, 1.0 / 30.0


def _steps(horizon_s=0.6, k=12):
    return [DT] + [(horizon_s - DT) / (k - 1)] * (k - 1)


def _track_sine(law, f_hz, planner=None, slew=100e3, p0=10e3, amp=8e3, cycles=6):
    """One muscle, shape = J P (J = 1e-4 rad/Pa), the plant the regulators' exact lag with
    slew. Returns the RMS shape error over the last half, the commands and the pressures."""
    w = 2 * np.pi * f_hz
    jac = 1e-4
    n = int(round(cycles / f_hz / DT))
    p, last = np.zeros(1), np.zeros(1)
    err, us, ps = [], [], []
    ends = np.cumsum(planner.h) if planner is not None else None
    for i in range(n):
        t = i * DT
        err.append(jac * (p[0] - (p0 + amp * np.sin(w * t))))
        if law == "lag-free":
            u = np.array([p0 + amp * np.sin(w * t)])
        elif law == "lead":
            u = np.array([p0 + amp * np.sin(w * (t + TAU))])
        else:
            ff = (p0 + amp * np.sin(w * (t + ends)))[:, None]
            plan = planner.solve(np.array([p, p]), last, np.full((planner.k, 1, 1), jac), ff,
                                 np.zeros((planner.k, 1)))
            u = plan.u_pa[0]
        us.append(u[0])
        ps.append(p[0])
        p = lag_with_slew(p, u, TAU, slew, np.array([DT]))[0]
        last = u
    e = np.array(err[n // 2:])
    return float(np.sqrt(np.mean(e ** 2))), np.array(us), np.array(ps)


def _closed_form_rms(f_hz, lead_s, amp_rad):
    """The sampled lag's steady state under u_k = F(t_k + lead): per sample
    P = G(z) e^{i w lead} F with G(z) = (1 - a) / (z - a), z = e^{i w dt}, a = e^{-dt/tau}
    (the exact discretisation), so the error's RMS is |G e^{i w lead} - 1| amp / sqrt 2."""
    w = 2 * np.pi * f_hz
    a = np.exp(-DT / TAU)
    g = (1 - a) / (np.exp(1j * w * DT) - a)
    return abs(g * np.exp(1j * w * lead_s) - 1) * amp_rad / np.sqrt(2)


@pytest.mark.parametrize("f_hz", [0.2, 0.5, 0.8])
def test_the_plan_inverts_the_lag_where_the_lead_and_no_lead_fall_to_their_closed_forms(f_hz):
    planner = LagHorizonPlanner(LagModel(TAU, 100e3), _steps(), [30e3], rho=0.0, r=0.0)
    amp = 1e-4 * 8e3
    free, _, _ = _track_sine("lag-free", f_hz, p0=12e3)
    lead, _, _ = _track_sine("lead", f_hz, p0=12e3)
    plan, _, _ = _track_sine("horizon", f_hz, planner, p0=12e3)
    assert free == pytest.approx(_closed_form_rms(f_hz, 0.0, amp), rel=0.02)
    assert lead == pytest.approx(_closed_form_rms(f_hz, TAU, amp), rel=0.02)
    assert lead < free
    # The known limit: zero at the samples (OSQP's tolerance, 1e-5 in kPa, is 1e-6 rad).
    assert plan < 1e-4 and plan < 0.01 * lead, (plan, lead, free)


def test_the_box_and_the_slew_band_hold_where_they_bind():
    """A sinusoid past the limit (18 kPa peak, 14 kPa allowed) and a slew of 20 kPa/s (band
    S tau = 3 kPa, under the lag's inverse's need at 1 Hz): no command leaves [0, 14 kPa],
    none is more than S tau from the pressure it acts on, and the regulator never slews faster
    than S (it never slews at all: inside the band its lag alone acts)."""
    slew, top = 20e3, 14e3
    planner = LagHorizonPlanner(LagModel(TAU, slew), _steps(), [top], rho=0.0, r=0.0)
    _, u, p = _track_sine("horizon", 1.0, planner, slew=slew)
    assert u.min() >= 0.0 and u.max() <= top + 1e-6
    band = slew * TAU
    assert np.max(np.abs(u - p)) <= band * (1 + 1e-4)
    assert np.max(np.abs(u - p)) > 0.95 * band  # it binds: the test tests the constraint
    assert np.max(np.abs(np.diff(p))) <= slew * DT * (1 + 1e-6)
    assert u.max() > 0.99 * top  # the box binds too
    # Without the band the same plan asks for more than the regulator can follow.
    free = LagHorizonPlanner(LagModel(TAU, 1e9), _steps(), [top], rho=0.0, r=0.0)
    _, u_free, p_free = _track_sine("horizon", 1.0, free, slew=1e9)
    assert np.max(np.abs(u_free - p_free)) > 1.5 * band


def test_the_arm_lag_is_the_exact_cascade():
    """x' = A x + B u against a fine Euler integration of the two lags."""
    model = LagModel(TAU, 100e3, arm_tau_s=0.2)
    a, b = model.step(DT)
    x = np.zeros(2)
    h = DT / 20000
    for _ in range(20000):
        x = x + h * np.array([(1.0 - x[0]) / TAU, (x[0] - x[1]) / 0.2])
    np.testing.assert_allclose(b, x, rtol=1e-3)
    assert a[0, 1] == 0.0 and a[0, 0] == pytest.approx(np.exp(-DT / TAU), rel=1e-12)
    np.testing.assert_allclose(a @ np.array([1.0, 1.0]) + b * 1.0, [1.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("key, value", [
    ("horizon_s", 0.0), ("horizon_s", 11.0), ("steps", 0), ("arm_tau_s", -0.1),
    ("regularization", -1.0), ("effort_weight", -1e-3), ("table_bins", 1), ("aim_lead_s", 6.0),
    ("plan_from", "arm"),
    ("gain", 0.0)])
def test_bad_parameters_are_refused_by_name(key, value):
    with pytest.raises(ParamsError, match=key):
        choose("horizon", {key: value})
    with pytest.raises(ParamsError, match="not a parameter"):
        choose("horizon", {"horizon": 1.0})


def test_bad_plan_inputs_are_refused():
    with pytest.raises(ValueError, match="tau_s"):
        LagModel(0.0, 100e3)
    with pytest.raises(ValueError, match="slew"):
        LagModel(TAU, -1.0)
    with pytest.raises(ValueError, match="steps_s"):
        LagHorizonPlanner(LagModel(TAU, 100e3), [DT, -1.0], [30e3], 0.0, 0.0)
    with pytest.raises(ValueError, match="u_max"):
        LagHorizonPlanner(LagModel(TAU, 100e3), _steps(), [0.0], 0.0, 0.0)


def test_it_is_selectable_by_name_and_runs_a_tracking_trial_within_its_constraints(rig):
    assert "horizon" in available() and lookup("horizon") is Horizon
    choice = choose("horizon", {"horizon_s": "0.5", "steps": "10"})
    assert choice.params["horizon_s"] == 0.5 and choice.params["steps"] == 10
    assert choice.record()["name"] == "horizon"
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 4.0)
    # The budget rule has its own tests (tests/core/test_controllers.py); here a budget a
    # loaded box cannot overrun, so that every period is the controller's own command.
    proc = tracking_procedure(choice, rig, rig.controller, traj, budget_fraction=1e3)
    proc.prepare()
    plant = make_plant("chain", rig)
    grid = proc.controller.qp.model.grid
    rng = np.random.default_rng(0)
    dt = 1.0 / rig.controller.rate_hz
    band = rig.regulator.slew_rate_pa_s * rig.regulator.time_constant_s
    top = min(rig.max_pressures_pa + (rig.controller.max_pressure_pa,))
    gaps, commands, k = [], [], 0
    while True:
        est = truth_estimate(plant.grid, plant.theta, k * dt, rng, 0.01, model_grid=grid)
        before = plant.regulator_pressures_pa.copy()
        d = proc.step(est, k * dt)
        if d.outcome is not None:
            break
        assert d.fault is None, d.fault
        commands.append(d.command_pa)
        gaps.append(np.abs(d.command_pa - before))
        plant.step(dt, d.command_pa)
        k += 1
    commands = np.array(commands)
    assert commands.min() >= 0.0 and commands.max() <= top + 1e-6
    # Each command within S tau of the regulators' pressure it acts on, so they never slew.
    assert np.max(gaps) <= band * (1 + 1e-6)
    end = proc.end_summary
    assert end["unsolved"] == 0 and end["periods"] == k
    assert proc.last_record["status"] == "solved"
    # Tracking, not just commanding: after the start from rest the error is far below the
    # start's (the swing's own size).
    rms = proc.cycle_rms()
    assert len(rms) == 2 and rms[1] < 0.5 * rms[0], rms


def test_on_a_static_target_it_is_the_paper_p_form_and_says_so(rig):
    """No trajectory to plan along: the same commands as paper-p, bit for bit, each period."""
    from core.controllers.api import ControllerContext
    from core.controllers.procedure import ControllerProcedure
    from core.experiments import plant_target

    target = plant_target(rig, (15e3, 5e3))
    context = ControllerContext.of(rig, rig.controller)
    ref = ControllerProcedure(choose("paper-p"), context, target, 2.0, 0.5,
                              stop_at_convergence=False, budget_fraction=1e3)
    ours = ControllerProcedure(choose("horizon"), context, target, 2.0, 0.5,
                               stop_at_convergence=False, budget_fraction=1e3)
    plant = make_plant("chain", rig)
    grid = ref.controller.qp.model.grid
    rng = np.random.default_rng(3)
    dt = 1.0 / rig.controller.rate_hz
    moved = 0
    for k in range(30):
        est = truth_estimate(plant.grid, plant.theta, k * dt, rng, 0.01, model_grid=grid)
        a, b = ref.step(est, k * dt), ours.step(est, k * dt)
        assert a.fault is None and b.fault is None, (a.fault, b.fault)
        assert np.array_equal(a.command_pa, b.command_pa), (k, a.command_pa, b.command_pa)
        moved += bool(np.any(a.command_pa > 0))
        plant.step(dt, a.command_pa)
    assert moved > 20
    assert ours.last_record["note"].startswith("no periodic target")
