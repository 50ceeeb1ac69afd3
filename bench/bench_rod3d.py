"""The 3D statics (core/rod3d.py) against a continuum boundary-value solution of the same model
(issue 38), and the sizes of the model's simplifications. Run:

    .venv/bin/python bench/bench_rod3d.py                 # the table of docs/results.md
    .venv/bin/python bench/bench_rod3d.py --nodes 30 60 120 --json out.jsonl
    .venv/bin/python bench/bench_rod3d.py --part stability | random | controller

The reference is the continuum Kirchhoff rod of docs/model.md ("The rod in three dimensions")
solved by scipy.integrate.solve_bvp (collocation on an adaptive mesh, its own discretisation):
states x (3), the quaternion q of R (4, scalar first) and the world gravity moment G (3),

    x' = R e_3,   q' = q (0, kappa) / 2,   G' = -w (L - s) (R e_3) x e_z,
    x(0) = 0,     q(0) = the clamp's,     G(L) = 0,

with kappa(s) the root of K kappa - M_act(kappa; P) - R^T G = 0 at every point (Newton,
vectorised over the mesh). Nothing of the chain enters it except the starting guess of the
collocation (the chain's shape) and of each pointwise Newton (the chain's curvature there).
Cases: 10/20/30 kPa on one muscle and on two neighbouring ones, for 3 and 4 muscles around
the backbone (the first at 0.3 rad, so none lies on an axis); then one unequal pair, which
twists the rod (beyond the issue's aim).

"settled": the chain's equilibrium kicked along its most unstable direction and slid down
the energy to a stable one (Statics3D.settle; what the arm would do from a saddle), how far
its tip moved, its largest twist (1/m), and its own gap to the continuum BVP started from it
(n0: the first --nodes).
"min stiff" is the smallest eigenvalue of the chain's energy Hessian at its equilibrium,
N m/rad: negative, a saddle the arm would leave (docs/model.md); "snaps", continuation steps
at which the chain's load path ended in a fold and it slid to another branch.

Sizes printed after the table (docs/model.md):
- torsion: the tip's move when G J_t is made 100x stiffer, and the largest twist;
- shear and extension: the strains the Kirchhoff solution's internal force would cause in a
  shearable, extensible rod, with the silicone's own E A and G A and with the Cosserat plant's
  x100 (core/params.py, plant.shear/stretch_stiffness_scale), split into the weight's share
  and the muscles' (their tension, carried by the backbone in compression), and the tip's
  first-order move, |int R (nu - e_3) ds|.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
from scipy.integrate import solve_bvp

from core.models import muscle_shape_factor
from core.params import load_rig
from core.rod3d import Rod3DParams, Statics3D, planar_rotations, ring_rig, so3_exp, so3_log

FIRST_ANGLE_RAD = 0.3


# -- the continuum reference ---------------------------------------------------------------
def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """(4, m) unit quaternions (scalar first) -> (m, 3, 3)."""
    q = q / np.linalg.norm(q, axis=0)
    w, x, y, z = q
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def _matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """(m, 3, 3) -> (4, m), continuous along the rod (sign chosen against the previous)."""
    out = []
    for m in r:
        w = math.sqrt(max(1.0 + np.trace(m), 1e-300)) / 2
        if w > 0.1:
            q = np.array([w, (m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w),
                          (m[1, 0] - m[0, 1]) / (4 * w)])
        else:  # near a half turn: from the largest diagonal entry
            i = int(np.argmax(np.diag(m)))
            j, k = (i + 1) % 3, (i + 2) % 3
            v = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) / 2
            q = np.zeros(4)
            q[0] = (m[k, j] - m[j, k]) / (4 * v)
            q[1 + i], q[1 + j], q[1 + k] = v, (m[j, i] + m[i, j]) / (4 * v), \
                (m[k, i] + m[i, k]) / (4 * v)
        if out and q @ out[-1] < 0:
            q = -q
        out.append(q / np.linalg.norm(q))
    return np.array(out).T


class Continuum:
    """The continuum model's pointwise constitutive solve and its ODE, for solve_bvp."""

    def __init__(self, rig, layout, pressures_pa, rod3d: Rod3DParams, slack: bool):
        rod = rig.rod
        self.L = rod.length_m
        self.w = rod.weight_per_length_n_m
        g_mod = rod.youngs_modulus_pa / (2 * (1 + rod3d.poisson_ratio))
        ej = rod.bending_stiffness_n_m2
        self.k = np.array([ej, ej * rod3d.second_moment_ratio,
                           g_mod * rod3d.torsion_factor * rod.second_moment_m4])
        self.dirs = layout.bend_directions  # (N, 3)
        self.d = np.array(layout.offsets_m)
        ms = rig.muscles
        if any(m.span_start_m > 0 or m.span_end_m < self.L for m in ms):
            raise ValueError("the continuum reference takes muscles over the whole rod")
        p = np.maximum(np.asarray(pressures_pa, float) - [m.dead_zone_pa for m in ms], 0.0)
        self.c = p * np.array([m.force_scale * m.area_m2 for m in ms]) * self.d  # N m
        self.a = np.array([m.coefficient_a for m in ms])
        self.b = np.array([m.coefficient_b for m in ms])
        self.eps_max = np.array([m.max_contraction for m in ms])
        self.slack = slack
        self.kappa_guess = None  # (s, kappa) of the chain, the pointwise Newton's start

    def muscle_moment(self, kappa: np.ndarray) -> np.ndarray:
        """(m, 3) body-frame moment of the muscles at curvature (m, 3): each tension along its
        own line, F d (a n - b e_3) / lambda (docs/model.md)."""
        proj = kappa @ self.dirs.T  # (m, N)
        a = 1.0 - self.d * proj
        b = self.d * kappa[:, 2:3]
        lam = np.sqrt(a * a + b * b)
        eps = np.maximum(1.0 - lam, 0.0)
        f = muscle_shape_factor(eps, self.a, self.b, self.eps_max, self.slack)
        per = self.c * f / lam  # (m, N)
        out = (per * a) @ self.dirs
        out[:, 2] -= np.sum(per * b, axis=1)
        return out

    def curvature(self, s: np.ndarray, rhs: np.ndarray) -> np.ndarray:
        """kappa (m, 3) with K kappa - M_act(kappa) = rhs (m, 3), by damped Newton with a
        finite-difference Jacobian, all points at once."""
        s0, k0 = self.kappa_guess
        kappa = np.stack([np.interp(s, s0, k0[:, i]) for i in range(3)], -1)

        def res(kk):
            return self.k * kk - self.muscle_moment(kk) - rhs

        r = res(kappa)
        h = 1e-7
        for _ in range(60):
            if np.max(np.abs(r)) < 1e-14:
                break
            jac = np.empty(kappa.shape + (3,))
            for i in range(3):
                e = np.zeros(3)
                e[i] = h
                jac[:, :, i] = (res(kappa + e) - res(kappa - e)) / (2 * h)
            step = np.linalg.solve(jac, -r[..., None])[..., 0]
            alpha = np.ones(len(s))
            for _ in range(30):
                cand = kappa + alpha[:, None] * step
                r_c = res(cand)
                worse = np.max(np.abs(r_c), axis=1) > np.max(np.abs(r), axis=1)
                if not worse.any():
                    break
                alpha = np.where(worse, alpha / 2, alpha)
            kappa, r = cand, r_c
        return kappa

    def ode(self, s: np.ndarray, y: np.ndarray) -> np.ndarray:
        rot = _quat_to_matrix(y[3:7])  # (m, 3, 3)
        g_world = y[7:10].T  # (m, 3)
        rhs = np.einsum("mba,mb->ma", rot, g_world)  # R^T G
        kappa = self.curvature(s, rhs)
        t = rot[:, :, 2]
        q = y[3:7]
        w, v = q[0], q[1:4]
        k = kappa.T
        dq = 0.5 * np.concatenate([(-(v * k).sum(0))[None],
                                   w * k + np.cross(v.T, k.T).T])
        ez = np.array([0.0, 0.0, 1.0])
        dg = -self.w * (self.L - s)[:, None] * np.cross(t, ez)
        return np.concatenate([t.T, dq, dg.T])

    def bc(self, q_clamp: np.ndarray):
        def f(ya, yb):
            return np.concatenate([ya[0:3], ya[3:7] - q_clamp, yb[7:10]])
        return f


def continuum_solution(rig, layout, pressures_pa, chain, rod3d: Rod3DParams,
                       slack: bool = False, tol: float = 1e-9):
    """The continuum BVP from the chain's shape ``chain`` (StaticShape3D) as the guess:
    returns (tip (3,), solve_bvp's result)."""
    model = Continuum(rig, layout, pressures_pa, rod3d, slack)
    n = chain.rotations.shape[0]
    ds = model.L / n
    s_joint = np.arange(n + 1) * ds
    # The chain's joint frames as the guess (the tip joint takes the last segment's).
    frames = [rig_clamp(rig)]
    for i in range(1, n):
        u = so3_log(chain.rotations[i - 1].T @ chain.rotations[i])
        frames.append(chain.rotations[i - 1] @ so3_exp(0.5 * u))
    frames.append(chain.rotations[-1])
    quats = _matrix_to_quat(np.array(frames))
    g = np.zeros((n + 1, 3))
    t = chain.rotations[:, :, 2]
    w = rig.rod.weight_per_length_n_m
    centres = chain.points_m[:-1] + 0.5 * ds * t
    for i in range(n + 1):
        arm = centres[i:] - chain.points_m[i]
        g[i] = np.cross(arm, [0.0, 0.0, w * ds]).sum(0)
    y0 = np.concatenate([chain.points_m.T, quats, g.T])
    model.kappa_guess = (np.concatenate([s_joint[:-1], [model.L]]),
                         np.concatenate([chain.curvature, chain.curvature[-1:]]))
    q_clamp = _matrix_to_quat(rig_clamp(rig)[None])[:, 0]
    res = solve_bvp(model.ode, model.bc(q_clamp), s_joint, y0, tol=tol, max_nodes=200000)
    return res.sol(model.L)[0:3], res


def rig_clamp(rig):
    return planar_rotations(rig.rod.clamp_angle_rad)


# -- sizes of the simplifications ----------------------------------------------------------
def strain_sizes(rig, model, shape, scale: float) -> dict:
    """The linear strains the Kirchhoff solution's internal force would cause, with the
    silicone's E A and G A (nu from rod3d) times ``scale``, and the tip's first-order move."""
    rod = rig.rod
    ea = rod.youngs_modulus_pa * rod.area_m2 * scale
    ga = rod.youngs_modulus_pa / (2 * (1 + model.rod3d.poisson_ratio)) * rod.area_m2 * scale
    ds = model.grid.ds
    w = rod.weight_per_length_n_m
    kappa = shape.curvature
    frames = model.joint_frames(shape.rotations)
    # The force the part before joint i exerts on the part beyond, split: it holds up the
    # weight beyond (-W e_z) and, through the backbone, pushes back on the muscles' pull
    # (their tension acts on the part beyond along -t_j, so the backbone carries +F_j t_j).
    weight_beyond = w * (model.grid.length_m - model.grid.s_joints)
    a, b, lam = model._muscle_lines(kappa)
    mc = model.muscles
    f = muscle_shape_factor(model.contraction(kappa), mc.a, mc.b, mc.eps_max, model.slack)
    p_eff = mc.effective_pressures(shape.pressures_pa)
    tension = (mc.force_per_pa * model.muscles.span(model.grid.s_joints)) * f * p_eff[:, None]
    # Muscle j's unit tangent in the body frame: (a e_3 + b t_j) / lambda, t_j = e_3 x u_j.
    u = model.layout.positions / np.array(model.layout.offsets_m)[:, None]
    t_dir = np.cross([0.0, 0.0, 1.0], u)  # (N, 3)
    muscle_force_body = np.einsum("ji,ja->ia", tension * b / lam, t_dir)
    muscle_force_body[:, 2] += np.sum(tension * a / lam, axis=0)
    grav_body = -np.einsum("iba,b->ia", frames, [0.0, 0.0, 1.0]) * weight_beyond[:, None]
    out = {}
    for name, force in (("weight", grav_body), ("muscles", muscle_force_body),
                        ("both", grav_body + muscle_force_body)):
        strain = force / np.array([ga, ga, ea])
        # The backbone's axial force is -force_3 (tension positive); the strain's sign follows.
        world = np.einsum("iab,ib->ia", frames, strain)
        out[name] = {
            "max_axial": float(np.max(np.abs(strain[:, 2]))),
            "max_shear": float(np.max(np.linalg.norm(strain[:, :2], axis=1))),
            "tip_move_mm": float(np.linalg.norm(world.sum(0) * ds) * 1e3),
        }
    return out


# -- the bench -----------------------------------------------------------------------------
def cases():
    for n_muscles in (3, 4):
        for which in ("one", "two"):
            for p_kpa in (10.0, 20.0, 30.0):
                p = np.zeros(n_muscles)
                p[: 1 if which == "one" else 2] = p_kpa * 1e3
                yield n_muscles, which, p
    yield 3, "unequal", np.array([30e3, 10e3, 0.0])


def part_stability(rig) -> None:
    """The planar rig's one-muscle equilibria in 3D: the energy Hessian's smallest eigenvalue
    (N m/rad) as the out-of-plane bending (J_2 / J) and the torsion (J_t / J) stiffen."""
    pressures = (1e3, 2e3, 5e3, 10e3, 20e3, 30e3)
    print("planar rig, muscle 1 alone; smallest eigenvalue of the energy Hessian, N m/rad")
    print(f"{'J2/J':>6} {'Jt/J':>6} " + " ".join(f"{p / 1e3:>8g}kPa" for p in pressures))
    for ratio, torsion in ((1, 2), (3.8, 2.7), (10, 2), (1, 200), (3.8, 20), (100, 200)):
        solver = Statics3D(rig, rod3d=Rod3DParams(second_moment_ratio=ratio,
                                                  torsion_factor=torsion))
        vals = [solver.solve([p, 0.0]).min_stiffness_n_m for p in pressures]
        print(f"{ratio:>6g} {torsion:>6g} " + " ".join(f"{v:>+11.2e}" for v in vals))


def part_random(rig, count: int = 60, seed: int = 0) -> None:
    """Robustness: random pressure vectors (each muscle off with probability 0.3, else
    uniform in [0, 30] kPa) on 3 and 4 muscles, both laws: failures, CPU time, snaps,
    and how many equilibria are stable."""
    rng = np.random.default_rng(seed)
    for n_muscles in (3, 4):
        ring, layout = ring_rig(rig, n_muscles, FIRST_ANGLE_RAD)
        for slack in (False, True):
            solver = Statics3D(ring, layout, slack_muscles=slack)
            fails, times, stable, snaps = 0, [], 0, 0
            for _ in range(count):
                p = rng.uniform(0, 30e3, n_muscles) * (rng.uniform(size=n_muscles) < 0.7)
                t0 = time.process_time()
                try:
                    shape = solver.solve(p)
                    stable += shape.stable
                    snaps += shape.snaps > 0
                except Exception as exc:  # noqa: BLE001 - counted and shown
                    fails += 1
                    print(f"   failed at {np.round(p / 1e3, 2).tolist()} kPa: {exc}")
                times.append(time.process_time() - t0)
            t = np.array(times)
            print(f"N={n_muscles} {'slack' if slack else 'arm'} law: {count} solves, {fails} "
                  f"failed, {stable} stable, {snaps} with a snap; CPU s median "
                  f"{np.median(t):.3f}, max {t.max():.2f}")


def part_controller(rig, periods: int = 40, seed: int = 0) -> None:
    """The 3D QP on the planar rig with a planar target against core/controller.py: the
    largest difference of the commands over ``periods`` noisy periods, P and PD forms."""
    import dataclasses

    from core.controller import QPController
    from core.controller3d import QPController3D
    from core.statics import StaticsSolver

    statics = StaticsSolver(rig)
    target = statics.solve((10e3, 0.0)).theta
    start = statics.solve((2e3, 6e3)).theta
    for mode, extra in (("p", {}), ("pd", {"gain_lower_bound": 1e4, "regularization": 1e-2})):
        cfg = dataclasses.replace(rig.controller, model_correction=False,
                                  model_shape_lowpass_s=0.0, mode=mode, **extra)
        flat, solid = QPController(rig, cfg), QPController3D(rig, config=cfg)
        rng = np.random.default_rng(seed)
        worst_p, worst_k, t2, t3 = 0.0, 0.0, [], []
        for k in range(periods):
            theta = start + (target - start) * k / periods + rng.normal(scale=0.02,
                                                                       size=start.shape)
            omega = rng.normal(scale=0.3, size=start.shape)
            w3 = np.zeros((start.size, 3))
            w3[:, 0] = -omega
            a = flat.solve(theta, target, omega)
            b = solid.solve(planar_rotations(theta), planar_rotations(target), w3)
            worst_p = max(worst_p, float(np.max(np.abs(a.pressures_pa - b.pressures_pa))))
            worst_k = max(worst_k, float(np.max(np.abs(a.gain - b.gain) / a.gain)))
            t2.append(a.solve_time_s)
            t3.append(b.solve_time_s)
        print(f"{mode} form, {periods} periods: max |dP| {worst_p:.2e} Pa, max relative "
              f"|dk| {worst_k:.2e}; solve median {np.median(t2) * 1e3:.2f} ms planar, "
              f"{np.median(t3) * 1e3:.2f} ms 3D")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--part", choices=["bvp", "stability", "random", "controller"],
                    default="bvp")
    ap.add_argument("--nodes", type=int, nargs="+", default=[30])
    ap.add_argument("--json", default="", help="append one JSON line per case to this file")
    ap.add_argument("--tol", type=float, default=1e-9, help="solve_bvp's tolerance")
    args = ap.parse_args(argv)
    rig = load_rig()
    if args.part != "bvp":
        {"stability": part_stability, "random": part_random,
         "controller": part_controller}[args.part](rig)
        return
    rod3d = Rod3DParams()
    stiff_torsion = Rod3DParams(torsion_factor=rod3d.torsion_factor * 100)
    rows = []
    print(f"{'N':>2} {'pressed':>8} {'P kPa':>12} " + " ".join(
        f"{'gap n=' + str(n) + ' mm':>14}" for n in args.nodes)
        + f" {'bvp nodes':>9} {'bvp res':>8} {'chain s':>7} {'bvp s':>6} {'twist max':>9}"
        f" {'GJx100 tip mm':>13} {'min stiff':>9} {'snaps':>5} | settled: {'moved mm':>8}"
        f" {'twist':>6} {'gap n0 mm':>9}")
    for n_muscles, which, p in cases():
        ring, layout = ring_rig(rig, n_muscles, FIRST_ANGLE_RAD)
        gaps, row = [], {"n_muscles": n_muscles, "pressed": which,
                         "pressures_kpa": (p / 1e3).tolist()}
        ref_tip = None
        for n in args.nodes:
            solver = Statics3D(ring, layout, n)
            t0 = time.process_time()
            shape = solver.solve(p)
            t_chain = time.process_time() - t0
            if ref_tip is None:
                t0 = time.process_time()
                ref_tip, res = continuum_solution(ring, layout, p, shape, rod3d, tol=args.tol)
                t_bvp = time.process_time() - t0
                row.update(bvp_status=int(res.status), bvp_nodes=int(res.x.size),
                           bvp_max_residual=float(np.max(res.rms_residuals)),
                           tip_continuum_m=ref_tip.tolist(), chain_cpu_s=t_chain,
                           bvp_cpu_s=t_bvp)
                base_shape, base_solver = shape, solver
            gaps.append(float(np.linalg.norm(shape.tip_m - ref_tip)) * 1e3)
        row["tip_gap_mm"] = dict(zip(map(str, args.nodes), gaps, strict=True))
        stiff = Statics3D(ring, layout, args.nodes[0], rod3d=stiff_torsion).solve(p)
        row["torsion_x100_tip_move_mm"] = float(
            np.linalg.norm(stiff.tip_m - base_shape.tip_m) * 1e3)
        row["max_twist_per_m"] = float(np.max(np.abs(base_shape.curvature[:, 2])))
        row["min_stiffness_n_m"] = base_shape.min_stiffness_n_m
        row["snaps"] = base_shape.snaps
        # Where the arm would go from a saddle: settled (kicked, down the energy), and that
        # shape against the continuum too (its own BVP, from the settled chain).
        settled = base_solver.settle(base_shape)
        row["settled_stable"] = settled.stable
        row["settled_moved_mm"] = float(np.linalg.norm(settled.tip_m - base_shape.tip_m) * 1e3)
        row["settled_twist_per_m"] = float(np.max(np.abs(settled.curvature[:, 2])))
        if settled is base_shape:
            row["settled_gap_mm"] = gaps[0]
        else:
            tip_s, res_s = continuum_solution(ring, layout, p, settled, rod3d, tol=args.tol)
            row["settled_gap_mm"] = float(np.linalg.norm(settled.tip_m - tip_s) * 1e3)
            row["settled_bvp_status"] = int(res_s.status)
        row["strains_x1"] = strain_sizes(ring, base_solver.model, base_shape, 1.0)
        row["strains_x100"] = strain_sizes(ring, base_solver.model, base_shape, 100.0)
        rows.append(row)
        pk = "/".join(f"{v:g}" for v in p / 1e3)
        print(f"{n_muscles:>2} {which:>8} {pk:>12} " + " ".join(f"{g:>14.4f}" for g in gaps)
              + f" {row['bvp_nodes']:>9} {row['bvp_max_residual']:>8.1e}"
              f" {row['chain_cpu_s']:>7.2f} {row['bvp_cpu_s']:>6.1f}"
              f" {row['max_twist_per_m']:>9.2e} {row['torsion_x100_tip_move_mm']:>13.3f}"
              f" {row['min_stiffness_n_m']:>+9.2e} {row['snaps']:>5} |"
              f" {'stable' if row['settled_stable'] else 'SADDLE':>7}"
              f" {row['settled_moved_mm']:>8.1f}"
              f" {row['settled_twist_per_m']:>6.1f} {row['settled_gap_mm']:>9.4f}")
        if row["bvp_status"] != 0:
            print(f"   solve_bvp status {row['bvp_status']}: not converged")
    print("\nsimplifications (the Kirchhoff solution's force in a shearable, extensible rod):")
    print(f"{'N':>2} {'pressed':>8} {'P kPa':>12} {'scale':>5} {'share':>8} {'axial':>8} "
          f"{'shear':>8} {'tip mm':>8}")
    for row in rows:
        pk = "/".join(f"{v:g}" for v in row["pressures_kpa"])
        for scale in ("x1", "x100"):
            for share, v in row[f"strains_{scale}"].items():
                print(f"{row['n_muscles']:>2} {row['pressed']:>8} {pk:>12} {scale:>5} "
                      f"{share:>8} {v['max_axial']:>8.2e} {v['max_shear']:>8.2e} "
                      f"{v['tip_move_mm']:>8.3f}")
    if args.json:
        with open(args.json, "a") as fh:
            for row in rows:
                fh.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
