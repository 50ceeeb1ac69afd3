"""The controller interface (issue 37, core/controllers/): the paper's forms as controllers
command exactly what TrialProcedure commands; every controller's output passes the one
pressure check, and one that raises or overruns its budget is a fault."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from core.controller import QPController
from core.controllers.api import ControllerContext, ParamsError
from core.controllers.procedure import ControllerProcedure
from core.controllers.registry import BUILTINS, UnknownController, choose
from core.estimation import truth_estimate
from core.experiments import plant_target
from core.plants import make_plant
from core.procedure import TrialProcedure
from tests.helpers.misbehaving_controller import Misbehave


@pytest.mark.parametrize("mode", ["p", "pd"])
def test_the_paper_adapters_command_exactly_what_trial_procedure_commands(rig, mode):
    """Lock-step on the chain with camera-like noise, both procedures given each estimate:
    the commands are bit-identical every period (the adapter is the same QP, called alike)."""
    import dataclasses

    config = dataclasses.replace(rig.controller, mode=mode)
    target = plant_target(rig, (15e3, 5e3))
    ref = TrialProcedure(QPController(rig, config), target, 3.0, 0.5,
                         stop_at_convergence=False)
    ours = ControllerProcedure(choose(f"paper-{mode}"), ControllerContext.of(rig, config),
                               target, 3.0, 0.5, stop_at_convergence=False)
    plant = make_plant("chain", rig)
    grid = ref.controller.model.grid
    rng = np.random.default_rng(3)
    dt = 1.0 / config.rate_hz
    differed = 0
    for k in range(60):
        t = k * dt
        est = truth_estimate(plant.grid, plant.theta, t, rng, 0.01, model_grid=grid)
        a, b = ref.step(est, t), ours.step(est, t)
        assert a.fault is None and b.fault is None, (a.fault, b.fault)
        assert np.array_equal(a.command_pa, b.command_pa), (k, a.command_pa, b.command_pa)
        assert a.output.error_norm == b.output.error_norm
        differed += not np.array_equal(a.command_pa, ref.last_command * 0)
        plant.step(dt, a.command_pa)
    assert differed > 30  # the loop commanded pressures, not only the safe zero
    assert ours.calls == 60 and ours.last_record["residual"] >= 0


def test_a_procedure_pickles_as_its_choice_and_builds_where_it_runs(rig):
    target = plant_target(rig, (10e3, 0.0))
    proc = ControllerProcedure(choose("paper-p"), ControllerContext.of(rig, rig.controller),
                               target, 1.0, 0.5)
    _ = proc.controller  # built here: the pickle must not carry it
    back = pickle.loads(pickle.dumps(proc))
    assert back._controller is None and back.choice == proc.choice
    assert back.controller is not proc.controller


def _run(rig, how: str, periods: int = 8, **params):
    params.setdefault("after", 3)
    ctx = ControllerContext.of(rig, rig.controller)
    target = plant_target(rig, (10e3, 0.0))
    proc = ControllerProcedure(choose("test-misbehave", {"how": how, **params}), ctx,
                               target, 10.0, 0.5)
    grid = QPController(rig).model.grid
    rng = np.random.default_rng(0)
    for k in range(periods):
        est = truth_estimate(grid, np.zeros(grid.n), k / 30, rng, 0.0, model_grid=grid)
        d = proc.step(est, k / 30)
        if d.fault is not None:
            return k, d, proc
    return None, None, proc


@pytest.fixture(autouse=True)
def _misbehave_registered(monkeypatch):
    monkeypatch.setitem(BUILTINS, Misbehave.name, Misbehave)


@pytest.mark.parametrize("how, words", [
    ("45kpa", "muscle 1: 45000 Pa outside [0, 30000] Pa"),
    ("nan", "muscle 2: nan is not finite"),
    ("length", "need 2 pressures (one per channel), got 3"),
    ("raise", "raised RuntimeError: deliberate failure"),
    ("fault", "its model does not hold"),
])
def test_a_refused_command_or_a_raise_is_a_fault_with_the_safe_pressure(rig, how, words):
    k, d, proc = _run(rig, how)
    assert k == 3, "the three good periods commanded, the fourth faulted"
    assert words in d.fault and d.output.fault == d.fault
    assert np.array_equal(d.command_pa, np.zeros(2))
    assert proc.end_summary is None  # called, returned nothing: the hook ran once
    assert proc._ended


def test_a_controller_over_its_budget_three_times_in_a_row_faults(rig):
    """1.5 times its budget each call (within a period): a fault on the third call in a row
    (one long call may be another thread holding the GIL), each call's time in the reason."""
    k, d, proc = _run(rig, "sleep", periods=5, after=0, sleep_periods=0.75)
    assert k == 2, "the third call over budget faults"
    assert "overran its period budget 3 periods in a row" in d.fault and "> 16.7 ms" in d.fault
    assert all(v > 0.02 for v in proc.overruns)  # each slept 25 ms


def test_a_controller_that_sleeps_ten_periods_faults_on_its_first_call(rig):
    k, d, _ = _run(rig, "sleep", periods=3, after=0, sleep_periods=10.0)
    assert k == 0 and "more than 1 period in one call" in d.fault, d.fault


def test_one_call_over_budget_is_forgiven(rig):
    """Over budget once, then within it: the run starts again (no fault)."""
    class Once(Misbehave):
        def compute(self, inp):
            if self.k == 1:
                self.params = type(self.params)(how="sleep", after=0, sleep_periods=0.75)
            elif self.k == 2:
                self.params = type(self.params)(how="sleep", after=10**6)
            return super().compute(inp)

    BUILTINS[Misbehave.name] = Once
    k, _d, proc = _run(rig, "sleep", periods=6, after=1, sleep_periods=0.75)
    assert k is None and proc.calls == 6 and proc.overruns == []
    assert proc.worst_call_s > proc.budget_s  # the one long call happened


def test_bad_choices_are_named(rig):
    with pytest.raises(UnknownController, match="no controller 'nope'.*paper-p, paper-pd"):
        choose("nope")
    with pytest.raises(ParamsError, match="gain: not a parameter") as info:
        choose("test-misbehave", {"gain": 1.0})
    assert info.value.field == "gain"
    with pytest.raises(ParamsError, match="after: needs a number"):
        choose("test-misbehave", {"after": "many"})
    with pytest.raises(ParamsError, match="how: one of"):
        choose("test-misbehave", {"how": "sideways"})
    assert choose("test-misbehave", {"after": "2"}).params["after"] == 2  # --set's strings
    assert choose("paper-pd").record() == {"name": "paper-pd", "version": "1", "params": {}}


def test_an_experiment_runs_a_named_controller_alike(rig):
    """``softarm experiment ... --controller paper-p``: core.experiments.run_trial with the
    choice in its spec commands what the default (TrialProcedure) commands."""
    from core.experiments import TrialSpec, run_trial

    target = plant_target(rig, (15e3, 0.0))
    spec = TrialSpec(duration_s=1.0, seed=1)
    a = run_trial(rig, target, spec)
    b = run_trial(rig, target, TrialSpec(duration_s=1.0, seed=1, controller=choose("paper-p")))
    assert np.array_equal(a.command_pa, b.command_pa) and a.faults == b.faults == []
    assert np.any(a.command_pa > 0)
