"""Tracking with a named controller and the learning one (issue 37, core/controllers/
tracking.py, core/controllers/ilc.py): the paper's form on the tracking path commands exactly
what TrackingProcedure commands; the learning law converges on a linear plant with a known
first-order lag to its closed-form limit (docs/model.md, "Tracking that learns"); an unstable
learning gain falls back to the paper's controller with its reason; on the twin the ilc beats
the paper's P form after the first cycle, and what it learned seeds the next trial."""

from __future__ import annotations

import dataclasses
import json
import pickle

import numpy as np
import pytest

from core.controller import QPController
from core.controllers.api import ControllerContext, ParamsError
from core.controllers.ilc import CycleLearner
from core.controllers.registry import BUILTINS, choose
from core.controllers.tracking import cycle_rms, tracking_procedure
from core.estimation import truth_estimate
from core.experiments import TrialSpec, plant_trajectory, run_tracking
from core.plants import make_plant
from core.procedure import TrackingProcedure
from tests.helpers.misbehaving_controller import Misbehave


# -- the learning law on a linear plant --------------------------------------------------------
def _lag_plant_limit(r, a, b, gain, q, shift_samples):
    """The closed-form periodic limit of e = y - r under c <- Q (c + gain S e), for the plant
    y[t+1] = a y[t] + b (r[t] - c[t]) (a first-order lag, G(z) = b / (z - a)):
    E_inf = (1 - Q) E_0 / (1 - Q + Q gain S G) per harmonic, E_0 = (G - 1) R."""
    m = r.size
    w = 2 * np.pi * np.arange(m // 2 + 1) / m
    z = np.exp(1j * w)
    g = b / (z - a)
    s = np.exp(1j * w * shift_samples)
    e0 = (g - 1) * np.fft.rfft(r)
    e_inf = (1 - q) * e0 / (1 - q + q * gain * s * g)
    return np.fft.irfft(e0, n=m), np.fft.irfft(e_inf, n=m)


@pytest.mark.parametrize("gain, cutoff_hz, shift", [(0.8, 1.0, 2), (0.5, 0.8, 3), (1.2, 2.0, 1)])
def test_the_learning_converges_on_a_lagged_linear_plant_to_its_closed_form_limit(
        gain, cutoff_hz, shift):
    cycle_s, m = 2.0, 40
    dt = cycle_s / m
    tau = 0.15
    a = np.exp(-dt / tau)
    b = 0.9 * (1 - a)  # a static gain of 0.9: the plant falls short even at rest
    t = np.arange(m) * dt
    r = np.sin(2 * np.pi * t / cycle_s) + 0.4 * np.cos(6 * np.pi * t / cycle_s + 0.3)
    learner = CycleLearner(cycle_s, m, 1, gain, cutoff_hz, shift * dt)
    e0, e_inf = _lag_plant_limit(r, a, b, gain, learner.q, shift)
    y = 0.0
    last = np.zeros(m)
    for _cycle in range(400):
        for j in range(m):
            tj = _cycle * cycle_s + j * dt
            e = y - r[j]
            last[j] = e
            learner.observe(tj, np.array([e]))
            y = a * y + b * (r[j] - learner.at(tj)[0])
        learner.update()
    # Converged to the limit (to the float's noise), which learning made smaller than the
    # error without it, and which the filter keeps off zero (Q < 1 above DC).
    np.testing.assert_allclose(last, e_inf, atol=1e-8)
    assert np.sqrt(np.mean(e_inf ** 2)) < 0.9 * np.sqrt(np.mean(e0 ** 2))
    assert np.sqrt(np.mean(e_inf ** 2)) > 1e-4
    # Without the filter (Q = 1) the limit is zero: the error is learned away entirely.
    flat = CycleLearner(cycle_s, m, 1, gain, 1e6, shift * dt)
    assert np.allclose(_lag_plant_limit(r, a, b, gain, flat.q, shift)[1], 0.0, atol=1e-9)


def test_an_unstable_gain_diverges_on_the_linear_plant_as_the_condition_says():
    """|Q (1 - gain S G)| > 1 at a passed harmonic: the correction grows without bound (the
    stability condition of docs/model.md, on its wrong side)."""
    cycle_s, m = 2.0, 40
    dt = cycle_s / m
    a = np.exp(-dt / 0.15)
    b = 1 - a
    learner = CycleLearner(cycle_s, m, 1, 3.0, 1.0, 2 * dt)
    w = 2 * np.pi * np.arange(m // 2 + 1) / m
    g = b / (np.exp(1j * w) - a)
    assert np.max(np.abs(learner.q * (1 - 3.0 * learner.s * g))) > 1
    r = np.sin(2 * np.pi * np.arange(m) / m)
    y, peaks = 0.0, []
    for c in range(30):
        peak = 0.0
        for j in range(m):
            tj = c * cycle_s + j * dt
            learner.observe(tj, np.array([y - r[j]]))
            peak = max(peak, abs(y - r[j]))
            y = a * y + b * (r[j] - learner.at(tj)[0])
        learner.update()
        peaks.append(peak)
    assert peaks[-1] > 100 * peaks[1]


# -- the tracking procedure and the paper's forms on it --------------------------------------
@pytest.mark.parametrize("mode", ["p", "pd"])
def test_the_paper_forms_on_the_tracking_path_command_what_tracking_procedure_does(rig, mode):
    config = dataclasses.replace(rig.controller, mode=mode)
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 3.0)
    ref = TrackingProcedure(QPController(rig, config), traj)
    ours = tracking_procedure(choose(f"paper-{mode}"), rig, config, traj)
    ours.prepare()
    plant = make_plant("chain", rig)
    grid = ref.controller.model.grid
    rng = np.random.default_rng(4)
    dt = 1.0 / config.rate_hz
    for k in range(91):
        t = k * dt
        est = truth_estimate(plant.grid, plant.theta, t, rng, 0.01, model_grid=grid)
        x, y = ref.step(est, t), ours.step(est, t)
        if x.outcome is not None:
            assert y.outcome is not None and y.outcome.status == "completed"
            break
        assert x.fault is None and y.fault is None, (x.fault, y.fault)
        assert np.array_equal(x.command_pa, y.command_pa), (k, x.command_pa, y.command_pa)
        assert x.output.error_norm == y.output.error_norm
        np.testing.assert_array_equal(x.target.theta_markers_rad, y.target.theta_markers_rad)
        plant.step(dt, x.command_pa)
    else:
        raise AssertionError("the trajectory did not end")
    assert ref.summary() == ours.summary()


@pytest.mark.parametrize("how, says", [("nan", "not finite"), ("45kpa", "45000 Pa outside"),
                                       ("length", "need 2 pressures"),
                                       ("raise", "raised RuntimeError")])
def test_a_controller_that_misbehaves_on_a_tracking_trial_faults(rig, monkeypatch, how, says):
    monkeypatch.setitem(BUILTINS, Misbehave.name, Misbehave)
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 2.0)
    proc = tracking_procedure(choose(Misbehave.name, {"how": how, "after": 2}), rig,
                              rig.controller, traj)
    plant = make_plant("chain", rig)
    grid = QPController(rig).model.grid
    faults = []
    for k in range(5):
        est = truth_estimate(plant.grid, plant.theta, k / 30, None, 0.0, model_grid=grid)
        d = proc.step(est, k / 30)
        faults.append(d.fault)
        if d.fault:
            assert np.array_equal(d.command_pa, proc.safe_pa) and d.target is not None
    assert faults[:2] == [None, None] and says in (faults[2] or ""), faults
    assert pickle.loads(pickle.dumps(proc))._controller is None


# -- the ilc on the twin ---------------------------------------------------------------------
def _track(rig, controller, cycles=6, frequency_hz=0.2, seed=0, traj=None):
    traj = traj or plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), frequency_hz,
                                    cycles / frequency_hz)
    return run_tracking(rig, traj, TrialSpec(seed=seed, controller=controller))


def test_the_ilc_beats_the_paper_p_form_after_the_first_cycle_on_the_twin(rig):
    paper = _track(rig, None)
    ilc = _track(rig, choose("ilc"))
    assert not paper.faults and not ilc.faults
    p_rms = paper.summary.rms_error_after_first_cycle
    assert ilc.summary.rms_error_after_first_cycle < p_rms
    # Learning: the later cycles are well below the paper's every cycle, and it did not fall
    # back; the procedure's own per-cycle RMS and the controller's agree.
    assert max(ilc.cycle_rms[3:]) < 0.9 * min(paper.cycle_rms[1:]), (ilc.cycle_rms,
                                                                        paper.cycle_rms)
    end = ilc.end_summary
    assert end["fallback"] is None and end["cycles"] == 6
    np.testing.assert_allclose(end["cycle_rms"], ilc.cycle_rms, atol=1e-4)
    rec = ilc.last_record
    assert rec["cycle"] == 5 and rec["learning"] is True and len(rec["cycle_rms"]) == 5
    assert rec["correction_rms_rad"] > 0


def test_an_unstable_learning_gain_falls_back_to_the_paper_controller_with_its_reason(rig):
    r = _track(rig, choose("ilc", {"gain": 6.0}), cycles=8)
    end = r.end_summary
    assert end["fallback"] is not None and "grew cycle over cycle" in end["fallback"], end
    assert end["learned"] is None  # nothing diverged is offered as a seed
    assert r.last_record["learning"] is False and r.last_record["fallback"] == end["fallback"]
    # After the fallback the paper's controller alone: the last cycle is back near its RMS.
    paper = _track(rig, None, cycles=8)
    assert r.cycle_rms[-1] < 1.5 * paper.cycle_rms[-1], (r.cycle_rms, paper.cycle_rms)


def test_what_the_ilc_learned_seeds_the_next_trial(rig):
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 8.0)
    first = _track(rig, choose("ilc"), traj=traj)
    learned = first.end_summary["learned"]
    text = json.dumps(learned)
    assert len(text) < 8000 and learned["cycle_s"] == pytest.approx(2.0)
    seeded = _track(rig, choose("ilc", {"learned": text}), traj=traj, seed=1)
    fresh = _track(rig, choose("ilc"), traj=traj, seed=1)
    assert seeded.end_summary["seed"] == "used"
    # Cycle 1 (the first after the start from rest) already has the learned correction.
    assert seeded.cycle_rms[1] < 0.9 * fresh.cycle_rms[1], (seeded.cycle_rms, fresh.cycle_rms)
    other = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.25, 4.0)
    refused = _track(rig, choose("ilc", {"learned": text}), traj=other)
    assert refused.end_summary["seed"].startswith("refused: learned for a 2 s cycle")


@pytest.mark.parametrize("params, field", [({"gain": 0}, "gain"), ({"gain": "x"}, "gain"),
                                           ({"correct": "all"}, "correct"),
                                           ({"learned": "{"}, "learned"),
                                           ({"learned": '{"kind": "x"}'}, "learned"),
                                           ({"bins": 1}, "bins"), ({"speed": 1}, "speed"),
                                           ({"project": "all"}, "project")])
def test_bad_ilc_parameters_are_refused_naming_the_field(params, field):
    with pytest.raises(ParamsError, match=field):
        choose("ilc", params)


def test_cycle_rms_counts_each_cycle_and_drops_a_short_last_one():
    t = np.arange(0, 2.35, 0.1)
    err = np.where(t < 1.0 - 1e-9, 1.0, 2.0)
    assert cycle_rms(t, err, 1.0) == pytest.approx([1.0, 2.0])  # 2.0-2.3 is under half a cycle
    assert cycle_rms(t, err, None) == []


def test_a_static_target_runs_the_paper_form_and_says_so(rig):
    from core.controllers.procedure import ControllerProcedure
    from core.experiments import plant_target

    target = plant_target(rig, (10e3, 0.0))
    proc = ControllerProcedure(choose("ilc"), ControllerContext.of(rig, rig.controller),
                               target, 1.0, 0.5)
    plant = make_plant("chain", rig)
    est = truth_estimate(plant.grid, plant.theta, 0.0, None, 0.0,
                         model_grid=QPController(rig).model.grid)
    d = proc.step(est, 0.0)
    assert d.fault is None and proc.last_record["learning"] is False
    assert "no periodic target" in proc.last_record["note"]


def test_the_ilc_builds_its_tables_before_the_first_period_not_inside_one(rig):
    """prepare() (the loop process's command thread) gives the controller the trajectory: every
    phase bin's projector is built then, and the periods add none (no statics solve inside a
    period's budget)."""
    traj = plant_trajectory(rig, (10e3, 0.0), (0.0, 10e3), 0.5, 4.0)
    proc = tracking_procedure(choose("ilc"), rig, rig.controller, traj)
    proc.prepare()
    built = dict(proc.controller._projectors)
    assert len(built) == 40
    plant = make_plant("chain", rig)
    grid = QPController(rig).model.grid
    for k in range(90):
        est = truth_estimate(plant.grid, plant.theta, k / 30, None, 0.0, model_grid=grid)
        d = proc.step(est, k / 30)
        assert d.fault is None, d.fault
        plant.step(1 / 30, d.command_pa)
    assert proc.controller._projectors.keys() == built.keys()
    assert proc.last_record["cycle"] == 1
