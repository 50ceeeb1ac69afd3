"""Posture convergence in 3D (issue 38): the paper's controller in its 3D form
(core/controller3d.py) on the 3D PyElastica rod (core/plant_elastica3d.py), from rest to a
target shape, in lock-step, as core.experiments.run_trial does in the plane. ``Trial3DSpec.plant``
"chain" runs it on the 3D chain (core/plant3d.py) instead: the controller's own model, a twin,
not a validation. The backbone is the rig file's [rod3d] unless ``rod3d=`` is given.

- Targets: the 3D model's statics (core/rod3d.py, ``Statics3D`` with the arm's muscle law,
  the rig's [plant] scales, as the planar chain's targets) at a pressure vector, named by
  a bend direction and a magnitude.
- State: the plant's frames at the markers, each turned by a seeded random rotation
  exp(N(0, noise^2 I_3)) (the planar experiments' per-marker angle noise, on all three
  axes), interpolated back onto the model's grid geodesically from the clamp's frame, the 3D
  form of core.estimation.grid_from_markers; ``noise_rad`` 0 is the plant's true shape.
- Error: the paper's ||e|| with each marker's angle error the rotation angle of R*^T R
  (|theta - theta*| on a planar shape), from the estimate as the planar trials report it;
  converged as core.procedure.ConvergenceRule: below ``stop_error`` for ``hold_s`` and still
  below at the end.
- Seed: as core.experiments: the plant's E and muscle force perturbed by N(0, 5 %) and the
  noise's generator.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from core.controller3d import QPController3D
from core.controllers.paper3d import AngularVelocity3D
from core.experiments import perturb_rig
from core.params import RigParams
from core.plant import perturbed_rig
from core.procedure import ConvergenceRule
from core.rod3d import (
    MuscleLayout3D,
    Rod3DParams,
    Statics3D,
    frames_at,
    slerp_profile,
    so3_exp,
    so3_log,
)

__all__ = ["PLANTS3D", "Target3D", "Trial3DSpec", "trial_parts", "target_from_statics",
           "estimate_rotations", "error_norm3d", "run_trial3d", "direction_targets",
           "max_twist_per_m"]


# The 3D plants a trial may run on (Trial3DSpec.plant).
PLANTS3D = ("elastica", "chain")


@dataclass(frozen=True)
class Target3D:
    """A 3D target: the segment rotations on the model's grid, its marker frames, and what
    made it."""

    rotations: np.ndarray  # (n, 3, 3)
    markers: np.ndarray  # (m, 3, 3)
    pressures_pa: tuple[float, ...]
    label: str = ""
    stable: bool = True  # the model's equilibrium (the Hessian's smallest eigenvalue > 0)
    tip_m: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Trial3DSpec:
    rate_hz: float = 30.0
    duration_s: float = 8.0
    noise_rad: float = 0.01
    hold_s: float = 0.5
    seed: int = 0
    perturbation: float = 0.05
    # overrides of the rig's [controller] (e.g. {"regularization": 1e-3}); P or PD form;
    # model_correction is False unless given here (run_trial3d)
    controller: tuple[tuple[str, object], ...] = ()
    # the simulated arm: "elastica" (PyElastica's 3D Cosserat rod, core/plant_elastica3d.py:
    # the independent judge) or "chain" (core/plant3d.py: the controller's own model, a twin)
    plant: str = "elastica"

    def __post_init__(self) -> None:
        for name in ("rate_hz", "duration_s", "hold_s"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        for name in ("noise_rad", "perturbation"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be non-negative, got {v!r}")
        if self.plant not in PLANTS3D:
            raise ValueError(f"plant must be one of {', '.join(PLANTS3D)}, got {self.plant!r}")


def target_from_statics(rig: RigParams, layout: MuscleLayout3D, pressures_pa, label: str = "",
                        rod3d: Rod3DParams | None = None) -> Target3D:
    """The model's equilibrium at ``pressures_pa`` with the arm's law and the rig's [plant]
    scales (core.experiments.plant_target's rule for the chain). Found by continuation from
    the straight rod, so symmetric loads give the symmetric (in-plane) shape even where it is
    a saddle of the round backbone (docs/model.md, "Stability"): ``stable`` says which."""
    statics = Statics3D(perturbed_rig(rig), layout, slack_muscles=False, rod3d=rod3d)
    shape = statics.solve(pressures_pa)
    grid = statics.model.grid
    markers = frames_at(grid, shape.rotations, statics.model.clamp_rotation)
    return Target3D(shape.rotations, markers, tuple(float(v) for v in pressures_pa), label,
                    shape.stable, tuple(float(v) for v in shape.tip_m))


def direction_targets(layout: MuscleLayout3D, magnitudes_pa) -> list[tuple[str, np.ndarray]]:
    """Four bend directions per magnitude P: on muscle 1 (P on it), between muscles 1 and 2
    (P/2 on each), on muscle 2, and between muscles 2 and 3 (the ring's neighbours, in angle
    order). P/2: two neighbours at P each curl the rod past a full turn from 10 kPa on a
    ring of three (each is contracted only by the curvature's component toward it), while at
    P/2 the bends are of the one-muscle ones' size (docs/results.md). Returns (label,
    pressures) pairs."""
    n = layout.n
    if n < 3:
        raise ValueError(f"bend directions around the backbone need >= 3 muscles, got {n}")
    order = np.argsort(np.mod(np.array(layout.angles_rad), 2 * math.pi))
    j1, j2, j3 = (int(order[i]) for i in range(3))
    out = []
    for p in magnitudes_pa:
        if not (np.isfinite(p) and p > 0):
            raise ValueError(f"magnitudes must be positive pressures, got {p!r}")
        for name, on in ((f"on {j1 + 1}", (j1,)), (f"between {j1 + 1},{j2 + 1}", (j1, j2)),
                         (f"on {j2 + 1}", (j2,)), (f"between {j2 + 1},{j3 + 1}", (j2, j3))):
            vec = np.zeros(n)
            vec[list(on)] = p / len(on)
            out.append((f"{name} @ {p / 1e3:g} kPa", vec))
    return out


def estimate_rotations(grid, rotations: np.ndarray, clamp: np.ndarray,
                       rng: np.random.Generator | None, noise_rad: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(grid rotations, marker frames) as the controller sees them: the frames at the markers,
    each turned by exp(N(0, noise^2 I)) in its body frame, then back onto the grid from the
    clamp's frame by geodesic interpolation (held beyond the last marker)."""
    markers = frames_at(grid, rotations, clamp)
    if rng is not None and noise_rad > 0:
        markers = markers @ so3_exp(rng.normal(0.0, noise_rad, (markers.shape[0], 3)))
    s = np.concatenate([[0.0], grid.marker_s_m])
    frames = np.concatenate([clamp[None], markers])
    query = np.minimum(grid.s_nodes, s[-1])
    return slerp_profile(s, frames, query), markers


def error_norm3d(markers: np.ndarray, target_markers: np.ndarray) -> float:
    """The paper's ||e|| over the markers, each error the angle of R*^T R (rad)."""
    u = so3_log(np.swapaxes(target_markers, -1, -2) @ markers)
    return float(np.linalg.norm(np.linalg.norm(u, axis=-1)))


def trial_parts(rig: RigParams, layout: MuscleLayout3D, spec: Trial3DSpec,
                rod3d: Rod3DParams | None = None):
    """(config, controller, plant, noise rng) of one 3D trial: the controller on the nominal
    model at the spec's rate and settings, the plant (``spec.plant``) perturbed by the spec's
    seed. The backbone: ``rod3d``, else the rig file's [rod3d] (``rig.rod3d``), for the plant
    as for the controller's model (core/rod3d.py reads the rig's by itself; the PyElastica rod
    is given it here)."""
    rod3d = rod3d or rig.rod3d
    # The model correction is off unless the spec asks for it (("model_correction", True)):
    # the issue-38 trials were reported on the paper's programme before the 3D controller had
    # it, and their commands keep meaning that (the rig's default is on, as in the plane).
    changes = {"model_correction": False, **dict(spec.controller)}
    config = dataclasses.replace(rig.controller, rate_hz=spec.rate_hz, **changes)
    ctrl = QPController3D(rig, layout, config, rod3d=rod3d)
    plant = _plant3d(spec.plant, perturb_rig(rig, spec.seed, spec.perturbation), layout, rod3d)
    return config, ctrl, plant, np.random.default_rng(spec.seed)


def _plant3d(name: str, rig: RigParams, layout: MuscleLayout3D, rod3d: Rod3DParams | None):
    if name == "chain":
        from core.plant3d import Plant3D

        return Plant3D(rig, layout, rod3d=rod3d)
    if name != "elastica":
        raise ValueError(f"plant must be one of {', '.join(PLANTS3D)}, got {name!r}")
    try:
        from core.plant_elastica3d import ElasticaPlant3D
    except ImportError as exc:
        raise ValueError(str(exc)) from exc
    return ElasticaPlant3D(rig, layout, rod3d=rod3d)


def max_twist_per_m(plant) -> float:
    """The largest |kappa_3| along the plant's rod (1/m): the PyElastica rod's own curvature
    vector, the chain's from its joints (core/rod3d.py ``Rod3DModel.curvature``)."""
    kappa = getattr(plant, "curvature_per_m", None)
    if kappa is None:
        kappa = plant.model.curvature(plant.rotations)
    return float(np.max(np.abs(kappa[:, 2])))


def run_trial3d(rig: RigParams, layout: MuscleLayout3D, target: Target3D, spec: Trial3DSpec,
                rod3d: Rod3DParams | None = None, record_every: int = 3) -> dict:
    """One closed-loop trial from rest at zero pressure; the whole ``duration_s`` runs. The
    controller keeps the nominal model (rig without [plant] scales, no seed perturbation)."""
    config, ctrl, plant, rng = trial_parts(rig, layout, spec, rod3d)
    grid = ctrl.model.grid
    clamp = ctrl.model.clamp_rotation
    rule = ConvergenceRule(config.stop_error, spec.hold_s)
    dt = 1.0 / spec.rate_hz
    steps = int(round(spec.duration_s * spec.rate_hz))
    errs, true_errs, cmds, tips, twist, failed = [], [], [], [], [], 0
    if plant.grid.n != grid.n:
        raise ValueError("the plant's grid must be the controller's")
    if (target.rotations.shape != (grid.n, 3, 3)
            or target.markers.shape != (len(grid.marker_s_m), 3, 3)):
        raise ValueError(f"the target must be on the controller's grid ({grid.n} segments, "
                         f"{len(grid.marker_s_m)} markers), got {target.rotations.shape}")
    if len(target.pressures_pa) != rig.n_muscles:
        raise ValueError(f"the target has {len(target.pressures_pa)} pressures, the rig "
                         f"{rig.n_muscles} muscles")
    # The PD form's angular velocities: the estimate's finite difference, low-passed, as the
    # loop's paper3d_pd (core/controllers/paper3d.py); zero target rate (a posture target).
    velocity = AngularVelocity3D() if config.mode == "pd" else None
    for k in range(steps):
        t = k * dt
        rot = plant.rotations
        est, markers = estimate_rotations(grid, rot, clamp, rng, spec.noise_rad)
        omega = None if velocity is None else velocity.update(est, t)
        res = ctrl.solve(est, target.rotations, omega,
                         omega_target=None if omega is None else np.zeros_like(omega))
        failed += int(not res.solved)
        err = error_norm3d(markers, target.markers)
        rule.update(err, t)
        if k % record_every == 0:
            errs.append(round(err, 5))
            true_errs.append(round(error_norm3d(frames_at(grid, rot, clamp), target.markers), 5))
            cmds.append([round(float(v), 1) for v in res.pressures_pa])
            tips.append([round(float(v), 5) for v in plant.points_m[-1]])
            twist.append(round(max_twist_per_m(plant), 4))
        plant.step(dt, res.pressures_pa)
    final = err
    converged = rule.converged_at is not None and final < config.stop_error
    tip = plant.points_m[-1]
    return {
        "label": target.label, "seed": spec.seed, "plant": spec.plant,
        "target_kpa": [v / 1e3 for v in target.pressures_pa],
        "target_stable": target.stable,
        "converged": bool(converged),
        "time_to_converge_s": rule.converged_at if converged else None,
        "final_error": final,
        "final_true_error": error_norm3d(frames_at(grid, plant.rotations, clamp),
                                         target.markers),
        "final_tip_gap_mm": 1e3 * float(np.linalg.norm(tip - np.array(target.tip_m))),
        "final_pressures_kpa": [float(v) / 1e3 for v in res.pressures_pa],
        "final_max_twist_per_m": max_twist_per_m(plant),
        "qp_failures": failed,
        "t_s": [round(i * record_every * dt, 4) for i in range(len(errs))],
        "error": errs, "true_error": true_errs, "command_pa": cmds, "tip_m": tips,
        "max_twist_per_m": twist,
        # The model correction's final |b| per body component (N m; twist: its estimate,
        # not applied) and its updates, when it ran (core/model_correction3d.py).
        "correction_peak_n_m": (None if ctrl.correction is None
                                else [float(v) for v in ctrl.correction.peak_n_m()]),
        "correction_updates": None if ctrl.correction is None else ctrl.correction.updates,
        "last_status": res.status,
    }
