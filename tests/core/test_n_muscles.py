"""Arms of N muscles in sections (issue 16): the rig rules, the statics against closed forms
per section, mirror symmetry per section, and the QP's optimality for N = 1, 2, 4, 6 against
an exact bounded least-squares solver (scipy's BVLS, an active-set method that ends at the
exact optimum) besides the reduced oracle."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from scipy.optimize import lsq_linear

from core.controller import QPController, problem_cost, reduced_oracle
from core.params import MAX_MUSCLES, MuscleParams, RigError, RodParams, load_rig, rig_from_dict
from core.statics import StaticsSolver

SECTIONED = "rigs/sim_2section.toml"


def sectioned_rig(n_sections: int, *, gravity: float = 9.81, single: bool = False):
    """The paper's rod in ``n_sections`` equal sections, a +side and a -side muscle on each
    (``single``: one +side muscle over the whole rod)."""
    rig = load_rig()
    length = rig.rod.length_m
    if single:
        muscles = (MuscleParams(name="only", side=1, span_start_m=0.0, span_end_m=length),)
    else:
        muscles = tuple(
            MuscleParams(name=f"s{k + 1}{'p' if side > 0 else 'm'}", side=side,
                         span_start_m=round(k * length / n_sections, 9),
                         span_end_m=round((k + 1) * length / n_sections, 9))
            for k in range(n_sections) for side in (1, -1))
    return rig.replace(muscles=muscles,
                       rod=dataclasses.replace(rig.rod, gravity_m_s2=gravity))


# -- the rig ----------------------------------------------------------------------------------


def test_the_two_section_rig_lists_four_muscles_and_fills_the_board_tables():
    rig = load_rig(SECTIONED)
    assert rig.n_muscles == 4
    assert rig.muscle_names == ("base_plus", "base_minus", "tip_plus", "tip_minus")
    assert [m.side for m in rig.muscles] == [1, -1, 1, -1]
    assert rig.board.n_channels == 4 and len(rig.board.pwm_per_pa) == 4
    assert rig.max_pressures_pa == (30e3,) * 4


def test_the_paper_rig_is_still_two_muscles_over_the_whole_rod():
    rig = load_rig()
    assert rig.n_muscles == 2
    assert all(m.span_start_m == 0.0 and m.span_end_m == rig.rod.length_m for m in rig.muscles)
    assert rig.board.pwm_zero == (0.0, 0.0)


@pytest.mark.parametrize("muscles, match", [
    ([], "1 to 8 muscles"),
    ([{"name": f"m{i}", "side": 1} for i in range(MAX_MUSCLES + 1)], "1 to 8 muscles"),
    ([{"name": "a", "side": 1}, {"name": "a", "side": -1}], "distinct names"),
    ([{"name": "a", "side": 2}], "side must be"),
    ([{"name": "a", "side": 1, "span_start_m": 0.2, "span_end_m": 0.1}], "greater than"),
    ([{"name": "a", "side": 1, "span_end_m": 0.5}], "exceeds L"),
])
def test_bad_muscle_lists_are_refused_with_the_rule(muscles, match):
    with pytest.raises(RigError, match=match):
        rig_from_dict({"muscles": muscles})


def test_board_tables_of_the_wrong_length_are_refused():
    four = [{"name": f"m{i}", "side": 1 if i % 2 else -1} for i in range(4)]
    with pytest.raises(RigError, match="one value per channel"):
        rig_from_dict({"muscles": four, "board": {"pwm_zero": [10, 0]}})
    rig = rig_from_dict({"muscles": four, "board": {"pwm_zero": [1, 2, 3, 4]}})
    assert rig.board.pwm_zero == (1.0, 2.0, 3.0, 4.0)


def test_statics_refuses_a_pressure_vector_of_the_wrong_length():
    solver = StaticsSolver(load_rig(SECTIONED))
    with pytest.raises(ValueError, match="4 finite numbers"):
        solver.solve((10e3, 0.0))


# -- statics: closed forms per section, symmetry ----------------------------------------------


def _arc_curvature(m: MuscleParams, rod: RodParams, pressure_pa: float) -> float:
    """Without gravity a section bent by one muscle is a circular arc: EJ kappa = d F(d kappa),
    F = pi r0^2 P [a (1 - d kappa)^2 - b], a quadratic in kappa; its root below eps_max / d."""
    ej, d = rod.bending_stiffness_n_m2, m.offset_m
    c = d * m.area_m2 * pressure_pa
    a, b = m.coefficient_a, m.coefficient_b
    # c a d^2 k^2 - (2 c a d + EJ) k + c (a - b) = 0
    qa, qb, qc = c * a * d * d, -(2 * c * a * d + ej), c * (a - b)
    return (-qb - math.sqrt(qb * qb - 4 * qa * qc)) / (2 * qa)


@pytest.mark.parametrize("pressures_kpa", [(3, 0, 0, 8), (0, 5, 12, 0), (20, 0, 0, 20),
                                           (6, 0, 6, 0)])
def test_without_gravity_each_section_is_the_arc_of_its_own_moment(pressures_kpa):
    rig = sectioned_rig(2, gravity=0.0)
    p = np.array(pressures_kpa, float) * 1e3
    solver = StaticsSolver(rig)
    shape = solver.solve(p)
    model, grid = solver.model, solver.model.grid
    kappa = model.curvature(shape.theta)
    for i, m in enumerate(rig.muscles):
        if p[i] == 0:
            continue
        inside = (grid.s_joints > m.span_start_m + 1e-9) & (grid.s_joints < m.span_end_m - 1e-9)
        expected = m.side * _arc_curvature(m, rig.rod, p[i])
        np.testing.assert_allclose(kappa[inside], expected, rtol=1e-9)
    # The centreline: two arcs joined at s = 0.15 m, each of its section's curvature. The grid's
    # joint at the boundary takes half of each section's muscles (core.models.MuscleColumns),
    # so the two arcs meet within O(ds) of the closed form.
    k1 = sum(m.side * _arc_curvature(m, rig.rod, p[i]) for i, m in enumerate(rig.muscles[:2])
             if p[i] > 0)
    k2 = sum(m.side * _arc_curvature(m, rig.rod, p[i]) for i, m in enumerate(rig.muscles[2:], 2)
             if p[i] > 0)
    s_m = np.asarray(rig.grid.marker_s_m)
    expected = np.where(s_m <= 0.15, k1 * s_m, k1 * 0.15 + k2 * (s_m - 0.15))
    np.testing.assert_allclose(shape.theta_markers_rad, expected, atol=0.6 * grid.ds
                               * abs(k1 - k2) + 1e-9)


def _mirror(p: np.ndarray) -> np.ndarray:
    """Swap each section's +side and -side pressure (muscles listed in +, - pairs)."""
    return p.reshape(-1, 2)[:, ::-1].ravel()


@pytest.mark.parametrize("n_sections", [1, 2, 3])
def test_mirror_pressures_per_section_give_the_mirror_shape(n_sections):
    rig = sectioned_rig(n_sections)
    solver = StaticsSolver(rig)
    rng = np.random.default_rng(n_sections)
    for _ in range(3):
        p = rng.choice([0.0, 2e3, 7e3, 15e3], size=rig.n_muscles)
        a, b = solver.solve(p), solver.solve(_mirror(p))
        np.testing.assert_allclose(b.theta, -a.theta, atol=1e-8)
        np.testing.assert_allclose(b.points_m[:, 0], -a.points_m[:, 0], atol=1e-9)
        np.testing.assert_allclose(b.points_m[:, 1], a.points_m[:, 1], atol=1e-9)


def test_opposite_pressures_on_two_sections_bend_the_arm_into_an_s():
    rig = load_rig(SECTIONED)
    theta = StaticsSolver(rig, slack_muscles=False).solve((15e3, 0.0, 0.0, 15e3)).theta
    grid = StaticsSolver(rig).model.grid
    kappa = np.diff(theta) / grid.ds
    base, tip = grid.s_joints[1:] < 0.15, grid.s_joints[1:] > 0.16
    # Curvature of one sign on the base section, of the other on most of the tip section:
    # the S that no two-muscle arm (one curvature sign along the whole rod) can make.
    assert np.all(kappa[base] > 0)
    assert np.mean(kappa[tip] < 0) > 0.8
    two = load_rig()
    for p in ((15e3, 0.0), (0.0, 15e3), (15e3, 15e3), (30e3, 5e3)):
        k2 = np.diff(StaticsSolver(two).solve(p).theta)
        assert np.all(k2 >= -1e-9) or np.all(k2 <= 1e-9)


# -- the QP for N = 1, 2, 4, 6 ----------------------------------------------------------------


def _rig_of(n: int):
    return {1: lambda: sectioned_rig(1, single=True), 2: load_rig, 4: lambda: load_rig(SECTIONED),
            6: lambda: sectioned_rig(3)}[n]()


def _states(rig, rng, count):
    """(theta, target) pairs: mixtures of equilibria at random pressure vectors, plus noise."""
    solver = StaticsSolver(rig)
    shapes = [solver.solve(rng.choice([0.0, 3e3, 10e3, 25e3], size=rig.n_muscles)).theta
              for _ in range(6)]
    for _ in range(count):
        a, b = shapes[rng.integers(len(shapes))], shapes[rng.integers(len(shapes))]
        lam = rng.uniform()
        yield a * lam + b * (1 - lam) + rng.normal(0, 0.02, a.shape), b


def _bvls(prob):
    """The scaled QP as bounded linear least squares, solved exactly by BVLS:
    rows sqrt(w) (c + Bs p + e k), sqrt(lam w) (k - 1), sqrt(mu) p; x = [p, k] in the box."""
    n, m = prob.bs.shape
    sw = np.sqrt(prob.w)
    a = np.zeros((2 * n + m, m + n))
    a[:n, :m] = sw[:, None] * prob.bs
    a[:n, m:] = np.diag(sw * prob.e)
    a[n:2 * n, m:] = np.diag(np.sqrt(prob.lam * prob.w))
    a[2 * n:, :m] = math.sqrt(prob.mu) * np.eye(m)
    rhs = np.concatenate([-sw * prob.c, np.sqrt(prob.lam * prob.w), np.zeros(m)])
    lo = np.concatenate([np.zeros(m), np.ones(n)])
    hi = np.concatenate([np.ones(m), np.full(n, prob.kappa_max)])
    res = lsq_linear(a, rhs, bounds=(lo, hi), method="bvls", tol=1e-14, lsmr_tol=None)
    return res.x[:m], res.x[m:]


@pytest.mark.parametrize("n", [1, 2, 4, 6])
def test_the_qp_meets_kkt_and_agrees_with_an_exact_solver(n):
    rig = _rig_of(n)
    assert rig.n_muscles == n
    # The paper's programme against the exact solver: no model correction (its shape
    # low-pass would make each solve's l another shape's than the oracle's).
    controller = QPController(rig, dataclasses.replace(rig.controller, model_correction=False))
    rng = np.random.default_rng(10 + n)
    for theta, target in _states(rig, rng, 15):
        res = controller.solve(theta, target)
        assert res.solved, res.status
        assert res.pressures_pa.shape == (n,)
        # (No range check: the commands are clamped on the way out; the KKT check below is on
        # the QP's own answer.)
        prob = controller.problem(theta, target)
        x_p, x_k = res.pressures_pa / prob.p_max_pa, res.gain / prob.scale
        # KKT: the projected gradient vanishes at OSQP's answer.
        r = prob.c + prob.bs @ x_p + prob.e * x_k
        grad = np.concatenate([2 * prob.bs.T @ (prob.w * r) + 2 * prob.mu * x_p,
                               2 * prob.w * (prob.e * r + prob.lam * (x_k - 1))])
        x = np.concatenate([x_p, x_k])
        lo = np.concatenate([np.zeros(n), np.ones(prob.e.size)])
        hi = np.concatenate([np.ones(n), np.full(prob.e.size, prob.kappa_max)])
        assert np.max(np.abs(np.clip(x - grad, lo, hi) - x)) < 1e-4
        # The exact optimum (BVLS) and the reduced oracle agree with each other, and OSQP's
        # cost is theirs to within its tolerance.
        p_exact, k_exact = _bvls(prob)
        p_oracle, k_oracle = reduced_oracle(prob)
        exact = problem_cost(prob, p_exact, k_exact)
        assert problem_cost(prob, p_oracle, k_oracle) <= exact * (1 + 1e-7) + 1e-12
        assert problem_cost(prob, x_p, x_k) <= exact * (1 + 1e-4) + 1e-9
        # At a small lambda the programme is nearly flat along some pressure directions of a
        # sectioned arm (only mu = 1e-5 curves them): OSQP's cost is the exact one (above)
        # while its pressures may sit up to ~300 Pa along such a direction (measured 0.009
        # of P_max at N = 6, lambda = 1e-4).
        np.testing.assert_allclose(x_p, p_exact, atol=1.5e-2)


def test_at_a_four_muscle_target_the_qp_asks_for_the_pressures_that_made_it():
    rig = load_rig(SECTIONED)
    p = np.array([12e3, 0.0, 0.0, 9e3])
    # The controller's own law (slack past eps_max): at its model's equilibrium l(P) = 0.
    target = StaticsSolver(rig, slack_muscles=True).solve(p).theta
    res = QPController(rig).solve(target, target)
    assert res.solved
    np.testing.assert_allclose(res.pressures_pa, p, atol=60.0)


# -- the command lines ------------------------------------------------------------------------


def test_shape_cli_takes_one_pressure_per_muscle(capsys):
    from app.cli import main

    assert main(["shape", "--rig", SECTIONED, "--pressures-kpa", "0", "15", "15", "0",
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["p_kpa"] == [0, 15, 15, 0]
    assert data["muscles"] == ["base_plus", "base_minus", "tip_plus", "tip_minus"]
    # The mirror of (15, 0, 0, 15): the base bends toward -theta, the tip back toward +theta.
    theta = np.array(data["theta_markers_rad"])
    assert theta[4] < -0.5 and theta[-1] > theta[4] + 0.5
    # The two-muscle flags still work, and give what the vector form gives.
    assert main(["shape", "--p1-kpa", "10", "--p2-kpa", "0", "--json"]) == 0
    pair = json.loads(capsys.readouterr().out)
    assert main(["shape", "--pressures-kpa", "10", "0", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["theta_markers_rad"] == pair["theta_markers_rad"]


@pytest.mark.parametrize("argv, words", [
    (["--rig", SECTIONED, "--pressures-kpa", "0", "15"], "has 4 muscles"),
    (["--rig", SECTIONED, "--p1-kpa", "1", "--p2-kpa", "0"], "has 4 muscles"),
    (["--rig", SECTIONED, "--pressures-kpa", "0", "15", "31", "0"], "tip_plus"),
    (["--pressures-kpa", "1", "1", "--p1-kpa", "1", "--p2-kpa", "1"], "not both"),
    (["--p1-kpa", "1"], "go together"),
    ([], "give the pressures"),
])
def test_shape_cli_refuses_a_wrong_pressure_vector_in_one_line(argv, words, capsys):
    from app.cli import main

    assert main(["shape", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]


@pytest.mark.parametrize("targets, words", [
    (["0,15"], "has 2 values"), (["0,15,15,x"], "not a comma-separated"),
    (["0,0,0,0"], "all zeros"), (["0,15,15,0", "0,15,15,0"], "twice"),
    (["0,15,45,0"], "outside [0, 30] kPa"),
])
def test_convergence_cli_refuses_bad_target_vectors(targets, words, capsys, tmp_path):
    from app.cli import main

    argv = ["experiment", "convergence", "--rig", SECTIONED, "--targets-kpa", *targets,
            "--trials", "1", "--workers", "1", "--out", str(tmp_path)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0]
    assert not (tmp_path / "convergence.json").exists()


def test_convergence_cli_runs_s_shaped_targets_on_the_two_section_arm(capsys, tmp_path):
    from app.cli import main

    assert main(["experiment", "convergence", "--rig", SECTIONED, "--targets-kpa",
                 "15,0,0,15", "--trials", "1", "--duration-s", "6", "--workers", "1",
                 "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "convergence.json").read_text())
    (trial,) = data["trials"]
    assert trial["target_pressure_kpa"] == [15, 0, 0, 15]
    assert len(trial["final_pressures_kpa"]) == 4
    assert set(data["per_pressure"]) == {"15,0,0,15"}
    assert trial["converged"] and trial["final_error"] < 0.15


# -- calibration: one force scale and dead zone per muscle ------------------------------------


def test_calibration_fits_each_muscle_of_the_two_section_arm():
    from core.calibration import (
        SweepData,
        antagonist_pairs,
        apply_parameters,
        default_sweep_pressures,
        fit,
        parameter_names,
    )

    rig = load_rig(SECTIONED)
    assert antagonist_pairs(rig) == [(0, 1), (2, 3)]
    assert parameter_names(4)[1:5] == tuple(f"force_scale_{k}" for k in range(1, 5))
    points = [p for p in default_sweep_pressures(rig.max_pressures_pa, antagonist_pairs(rig))
              if max(p) <= 10e3]
    assert all(len(p) == 4 for p in points)
    # The true arm: the tip's +side muscle 30 % weak, the base's -side one with a 1 kPa dead
    # zone. Noise-free angles from the statics; the fit must find those two and no others.
    truth = {"force_scale_3": 0.7, "dead_zone_2": 1e3}
    solver = StaticsSolver(apply_parameters(rig, truth))
    data = SweepData.from_points(points, [solver.solve(p).theta_markers_rad for p in points])
    free = ("force_scale_1", "force_scale_2", "force_scale_3", "force_scale_4", "dead_zone_2")
    result = fit(rig, data, free)
    assert result.values["force_scale_3"] == pytest.approx(0.7, abs=2e-3)
    assert result.values["dead_zone_2"] == pytest.approx(1e3, abs=20.0)
    for k in (1, 2, 4):
        assert result.values[f"force_scale_{k}"] == pytest.approx(1.0, abs=2e-3)


def test_calibration_refuses_a_muscle_the_rig_does_not_have():
    from core.calibration import SweepData, fit

    rig = load_rig()
    data = SweepData.from_points([(0.0, 0.0), (5e3, 0.0), (0.0, 5e3)],
                                 [StaticsSolver(rig).solve(p).theta_markers_rad
                                  for p in [(0.0, 0.0), (5e3, 0.0), (0.0, 5e3)]])
    with pytest.raises(ValueError, match="does not have"):
        fit(rig, data, ("force_scale_3",))


def test_calibrate_from_recorded_four_muscle_trials(tmp_path, capsys):
    from app.cli import main as softarm
    from core.calibration import apply_parameters
    from tests.core.test_calibration import _trials_db

    rig = load_rig(SECTIONED)
    points = [(0.0, 0.0, 0.0, 0.0), (3e3, 0.0, 0.0, 0.0), (0.0, 3e3, 0.0, 0.0),
              (0.0, 0.0, 3e3, 0.0), (0.0, 0.0, 0.0, 3e3), (8e3, 0.0, 0.0, 8e3),
              (0.0, 8e3, 8e3, 0.0), (5e3, 2e3, 2e3, 5e3)]
    solver = StaticsSolver(apply_parameters(rig, {"force_scale_4": 0.8}))
    _trials_db(tmp_path / "lab.db", [(p, solver.solve(p).theta_markers_rad) for p in points])
    code = softarm(["calibrate", "--rig", SECTIONED, "--from-trials", "7", "--db",
                               str(tmp_path / "lab.db"), "--free", "force_scale_4", "--json"])
    assert code == 0, capsys.readouterr().err
    out = json.loads(capsys.readouterr().out)
    fitted = {row["name"]: row["fitted"] for row in out["fit"]}
    assert fitted["force_scale_4"] == pytest.approx(0.8, abs=2e-3)
    # The two-muscle rig refuses those four-pressure samples, in one line.
    assert softarm(["calibrate", "--from-trials", "7", "--db",
                               str(tmp_path / "lab.db")]) == 2
    assert "has 2 muscles" in capsys.readouterr().err


@pytest.mark.parametrize("n", [1, 4, 6])
def test_the_pd_form_meets_kkt_for_n_muscles(n):
    rig = _rig_of(n)
    cfg = dataclasses.replace(rig.controller, mode="pd", gain_lower_bound=1e4, k_theta=1e4,
                              model_correction=False)
    controller = QPController(rig, cfg)
    rng = np.random.default_rng(40 + n)
    for theta, target in _states(rig, rng, 8):
        omega = rng.normal(0.0, 0.5, theta.shape)
        res = controller.solve(theta, target, omega)
        assert res.solved, res.status
        assert res.pressures_pa.shape == (n,)
        prob = controller.problem(theta, target, omega)
        x_p, x_k = res.pressures_pa / prob.p_max_pa, res.gain / prob.scale
        p_exact, k_exact = _bvls(prob)
        exact = problem_cost(prob, p_exact, k_exact)
        assert problem_cost(prob, x_p, x_k) <= exact * (1 + 1e-4) + 1e-9
        # At a small lambda the programme is nearly flat along some pressure directions of a
        # sectioned arm (only mu = 1e-5 curves them): OSQP's cost is the exact one (above)
        # while its pressures may sit up to ~300 Pa along such a direction (measured 0.009
        # of P_max at N = 6, lambda = 1e-4).
        np.testing.assert_allclose(x_p, p_exact, atol=1.5e-2)
