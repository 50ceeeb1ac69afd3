"""The rod in three dimensions: R(s) in SO(3), curvature vector kappa, muscles around the
backbone, and the statics for given pressures (issue 38; docs/model.md, "The rod in three
dimensions").

The planar model (core/models.py) is the moment balance of the part of the rod beyond s. The
same balance in 3D, in the body frame of the cross-section at s (Kirchhoff rod: no shear, no
extension), reads

    r(s) = K kappa - sum_j F_j(eps_j) d_j (a_j n_j - b_j e_3) / lambda_j - R^T G = 0    (3D-M1)
    G(s) = int_s^L (x(sigma) - x(s)) x (rho A g e_z) d sigma                          (3D-M2)

with K = diag(EJ_1, EJ_2, G_s J_t) (bending about both axes, torsion), n_j = (-sin phi_j,
cos phi_j, 0) the direction of curvature that contracts muscle j (it sits at r_j = d_j (cos
phi_j, sin phi_j, 0) in the body frame, so its tension pulls the rod's tangent toward it), and
the muscle's line e_3 + kappa x r_j = a_j e_3 + b_j (e_3 x r_j / d_j): a_j = 1 - d_j kappa . n_j,
b_j = d_j kappa_3, its stretch lambda_j = sqrt(a_j^2 + b_j^2) and its contraction eps_j =
max(1 - lambda_j, 0). The tension acts along the muscle's own line, hence the twist term. On a
bend without twist lambda_j = a_j and eps_j = d_j max(kappa . n_j, 0): the planar eps = d kappa
on the concave side, and the moment F d n_j.

Frames (docs/conventions.md, extended): the world frame is (x, y, z) with z down (gravity +z),
y toward the planar rig's muscle 1, x = y cross z. The body frame's third axis is the tangent;
at rest (straight down) the body axes are the world's. The planar angle theta turns the tangent
toward +y, which is a rotation by -theta about x: R = R_x(-theta), kappa = -theta' e_1. So the
planar rig's muscles sit at phi = +90 deg (muscle 1, side +1) and -90 deg (muscle 2), and on a
planar shape component 1 of (3D-M1) is minus the planar residual (models.py, eq. M1), term for
term: the 3D statics reproduce the planar statics to round-off (tests/core/test_rod3d.py).

Discretisation: the planar chain's, with rotations. n segments of ds, segment k's rotation R_k
(at its centre, where theta_k lives), joint i between segment i-1 (the clamp for i = 0) and i,
its turn Q_i = R_{i-1}^T R_i with rotation vector u_i and curvature kappa_i = u_i / l_i (l_0 =
ds/2, else ds). The weight of each segment sits at its centre, so (3D-M2) on the grid is
G_i = (sum_{k>=i} g ds S_k t_k) x e_z with the planar model's S_k. The residual at joint i is
(3D-M1) in segment i's frame, with K kappa - M_act carried there by SO(3)'s inverse left
Jacobian at u_i: that makes it exactly the derivative of the model's energy (bending, twist,
the muscles' work potential, the weight) with respect to a turn of joint i (a test checks it),
so equilibria are the energy's stationary points and Newton's matrix, the Jacobian in the
joints' turns, is its Hessian: each equilibrium says whether it is stable. On a planar shape
every turn is about e_1 and the carrying changes nothing.

The Jacobian is taken by central differences over the joints' turns Q_i exp(eta_i) (the part
beyond joint i turned rigidly about it), all 6n evaluated in one batched residual (vectorised
over leading axes): a few ms at n = 30, and its relative error is ~1e-10.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from core.kinematics import Grid, make_grid
from core.models import MuscleColumns, muscle_shape_factor
from core.params import RigParams, Rod3DParams

__all__ = [
    "hat",
    "vee",
    "so3_exp",
    "frames_at",
    "slerp_profile",
    "transport_frames",
    "so3_log",
    "rot_x",
    "rot_z",
    "planar_rotations",
    "planar_theta",
    "Rod3DParams",
    "MuscleLayout3D",
    "ring_rig",
    "Rod3DModel",
    "StaticShape3D",
    "Statics3DError",
    "Statics3D",
]

_EPS_CAP = 0.5  # the plants' law's cap past eps_max, as core/models.py


# -- SO(3) -------------------------------------------------------------------------------------
def hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) skew matrices: hat(a) b = a x b."""
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def vee(m: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 3): the axial vector of the skew part, (m - m^T)^vee / 2."""
    return 0.5 * np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0],
                           m[..., 1, 0] - m[..., 0, 1]], axis=-1)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """Rodrigues' formula, (..., 3) -> (..., 3, 3); series below 1e-4 rad."""
    w = np.asarray(w, dtype=float)
    th2 = np.sum(w * w, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    safe = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    k = hat(w)
    return np.eye(3) + a[..., None, None] * k + b[..., None, None] * (k @ k)


def so3_log(r: np.ndarray) -> np.ndarray:
    """The rotation vector of R, (..., 3, 3) -> (..., 3), for angles below pi.

    The angle is atan2(|vee|, (tr - 1)/2), not arccos of the trace: arccos loses half the
    digits at small angles, and a joint turns by ~0.1 rad at most; a rotation about one axis
    comes back as exactly that axis times its angle (the planar reduction is to round-off).
    """
    v = vee(r)
    s = np.sqrt(np.sum(v * v, axis=-1))
    c = 0.5 * (np.trace(r, axis1=-2, axis2=-1) - 1.0)
    th = np.arctan2(s, c)
    small = s < 1e-8
    factor = np.where(small, 1.0 + th * th / 6.0, th / np.where(small, 1.0, s))
    return v * factor[..., None]


def rot_x(angle: float | np.ndarray) -> np.ndarray:
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 0, 0] = 1.0
    out[..., 1, 1], out[..., 1, 2] = c, -s
    out[..., 2, 1], out[..., 2, 2] = s, c
    return out


def rot_z(angle: float | np.ndarray) -> np.ndarray:
    a = np.asarray(angle, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    out[..., 2, 2] = 1.0
    out[..., 0, 0], out[..., 0, 1] = c, -s
    out[..., 1, 0], out[..., 1, 1] = s, c
    return out


def planar_rotations(theta: np.ndarray) -> np.ndarray:
    """The planar angle theta (tangent turned from down toward +y) as R_x(-theta)."""
    return rot_x(-np.asarray(theta, dtype=float))


def planar_theta(rotations: np.ndarray) -> np.ndarray:
    """The planar angle of each tangent, atan2(t_y, t_z): the inverse of planar_rotations on
    a planar shape (|theta| < pi)."""
    t = np.asarray(rotations)[..., :, 2]
    return np.arctan2(t[..., 1], t[..., 2])


# -- parameters --------------------------------------------------------------------------------
@dataclass(frozen=True)
class MuscleLayout3D:
    """Where each of the rig's muscles sits around the backbone: angle phi_j (from body axis 1
    toward axis 2; rad) and radius d_j (m), in the rig's muscle (= board channel) order. The
    rest of each muscle (law, span, limits, calibration) is the rig's MuscleParams; its planar
    ``side`` is not read here (phi replaces it)."""

    angles_rad: tuple[float, ...]
    offsets_m: tuple[float, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "angles_rad", tuple(float(a) for a in self.angles_rad))
        object.__setattr__(self, "offsets_m", tuple(float(d) for d in self.offsets_m))
        if len(self.angles_rad) != len(self.offsets_m) or not self.angles_rad:
            raise ValueError("layout needs one angle and one offset per muscle")
        if not all(math.isfinite(a) for a in self.angles_rad):
            raise ValueError(f"muscle angles must be finite, got {self.angles_rad}")
        if not all(math.isfinite(d) and d > 0 for d in self.offsets_m):
            raise ValueError(f"muscle offsets must be positive, got {self.offsets_m}")

    @classmethod
    def from_rig(cls, rig: RigParams, angles_rad=None) -> MuscleLayout3D:
        """The layout of ``rig``'s muscles at ``angles_rad`` (one per muscle); by default the
        rig file's (``angle_deg``; without it the planar reading, phi = side x 90 deg: muscle 1
        toward +y)."""
        if angles_rad is None:
            angles_rad = rig.muscle_angles_rad
        angles = tuple(float(a) for a in angles_rad)
        if len(angles) != rig.n_muscles:
            raise ValueError(f"need one angle per muscle ({rig.n_muscles}), got {len(angles)}")
        return cls(angles, tuple(m.offset_m for m in rig.muscles))

    @property
    def n(self) -> int:
        return len(self.angles_rad)

    def rotated(self, psi_rad: float) -> MuscleLayout3D:
        """Every muscle turned by psi about the backbone."""
        return dataclasses.replace(self, angles_rad=tuple(a + psi_rad for a in self.angles_rad))

    @property
    def bend_directions(self) -> np.ndarray:
        """(N, 3) n_j, the body-frame curvature direction that contracts muscle j: the rod
        bends toward the muscle, about the axis e_3 x (cos phi, sin phi, 0)."""
        a = np.array(self.angles_rad)
        return np.stack([-np.sin(a), np.cos(a), np.zeros_like(a)], axis=-1)

    @property
    def positions(self) -> np.ndarray:
        """(N, 3) each muscle's line in the body frame, d_j (cos phi_j, sin phi_j, 0), m."""
        a, d = np.array(self.angles_rad), np.array(self.offsets_m)
        return np.stack([d * np.cos(a), d * np.sin(a), np.zeros_like(a)], axis=-1)

    def largest_gap_rad(self) -> float:
        """The widest angle around the backbone with no muscle in it. The muscles pull only,
        so a bend is available in every direction iff this gap is below pi (3 at 120 deg:
        2 pi/3; the planar pair at +-90 deg: exactly pi, only its plane)."""
        a = np.sort(np.mod(np.array(self.angles_rad), 2 * math.pi))
        gaps = np.diff(np.concatenate([a, [a[0] + 2 * math.pi]]))
        return float(np.max(gaps))

    def reach_note(self) -> str | None:
        """None when every bend direction is available, else a sentence naming the arc of
        directions no muscle bends toward (issue 38: stated when the rig loads). Directions
        are the muscles' phi, since the rod bends toward the muscle that pulls."""
        gap = self.largest_gap_rad()
        if gap < math.pi - 1e-9:
            return None
        a = np.sort(np.mod(np.array(self.angles_rad), 2 * math.pi))
        ext = np.concatenate([a, [a[0] + 2 * math.pi]])
        i = int(np.argmax(np.diff(ext)))
        lo, hi = math.degrees(ext[i]) % 360, math.degrees(ext[i + 1]) % 360
        return (f"no muscle bends the rod toward directions strictly between {lo:.0f} and "
                f"{hi:.0f} deg (a gap of {math.degrees(gap):.0f} deg >= 180): bends there "
                "are unreachable")


def ring_rig(rig: RigParams, n_muscles: int, first_angle_rad: float = 0.0, *,
             spans: tuple[tuple[float, float], ...] | None = None
             ) -> tuple[RigParams, MuscleLayout3D]:
    """A rig of ``n_muscles`` copies of ``rig``'s first muscle spaced evenly around the
    backbone (3 at 120 deg, 4 at 90 deg), the first at ``first_angle_rad``, each on the whole
    rod unless ``spans`` says otherwise; the rest of ``rig`` unchanged. The planar ``side`` of
    each copy alternates only to satisfy MuscleParams; the 3D model reads the layout."""
    base = rig.muscles[0]
    muscles = tuple(
        dataclasses.replace(base, name=f"muscle{j + 1}", side=1 if j % 2 == 0 else -1,
                            span_start_m=(spans[j][0] if spans else 0.0),
                            span_end_m=(spans[j][1] if spans else rig.rod.length_m))
        for j in range(n_muscles))
    out = rig.replace(muscles=muscles, board=dataclasses.replace(
        rig.board, pwm_zero=(), pwm_per_pa=(), monitor_zero_counts=(), monitor_pa_per_count=()))
    angles = [first_angle_rad + 2 * math.pi * j / n_muscles for j in range(n_muscles)]
    return out, MuscleLayout3D.from_rig(out, angles)


# -- the model ---------------------------------------------------------------------------------
class Rod3DModel:
    """The rod + muscles + gravity in 3D on the planar model's grid, for one rig and layout.

    Rotations are (..., n, 3, 3) arrays (segment k's body-to-world rotation); every method is
    vectorised over the leading axes, which the finite-difference Jacobian uses.
    """

    def __init__(self, rig: RigParams, layout: MuscleLayout3D | None = None,
                 n_nodes: int | None = None, *, rod3d: Rod3DParams | None = None,
                 slack_muscles: bool = True) -> None:
        self.rig = rig
        self.layout = layout or MuscleLayout3D.from_rig(rig)
        if self.layout.n != rig.n_muscles:
            raise ValueError(f"layout has {self.layout.n} muscles, the rig {rig.n_muscles}")
        # The backbone's 3D stiffnesses: the argument, else the rig file's [rod3d], else a
        # round section's (core/params.py Rod3DParams).
        self.rod3d = rod3d or rig.rod3d or Rod3DParams()
        self.slack = slack_muscles
        self.grid: Grid = make_grid(rig, n_nodes)
        g = self.grid
        n = g.n
        rod = rig.rod
        self.ej = rod.bending_stiffness_n_m2
        shear_modulus = rod.youngs_modulus_pa / (2.0 * (1.0 + self.rod3d.poisson_ratio))
        self.gj = shear_modulus * self.rod3d.torsion_factor * rod.second_moment_m4
        self.stiffness = np.array([self.ej, self.ej * self.rod3d.second_moment_ratio, self.gj])
        self.rho_j = rod.rotational_inertia_kg_m
        self.segment_mass_kg = rod.density_kg_m3 * rod.area_m2 * g.ds
        # The planar model's S_k (core/models.py): the mass beyond segment k seen from its own
        # joint, the segment itself counting half.
        self.mass_beyond = self.segment_mass_kg * (n - 1 - np.arange(n) + 0.5)
        self._gds = rod.gravity_m_s2 * g.ds * self.mass_beyond
        self.muscles = MuscleColumns(rig.muscles, rod.length_m)
        mc = self.muscles
        self.n_muscles = rig.n_muscles
        self._eps_limit = mc.eps_max if slack_muscles else np.full_like(mc.eps_max, _EPS_CAP)
        self._dirs = self.layout.bend_directions  # (N, 3)
        self._d = np.array(self.layout.offsets_m)[:, None]  # (N, 1)
        # d_j pi r0^2 (force scale) on its span, N m / Pa, (N, n): the planar moment_per_pa
        # without the side (the direction n_j carries it).
        self._moment_per_pa = self._d * mc.force_per_pa * mc.span(g.s_joints)
        self.clamp_rotation = planar_rotations(rod.clamp_angle_rad)

    # -- kinematics ------------------------------------------------------------------------
    def _previous(self, rotations: np.ndarray) -> np.ndarray:
        clamp = np.broadcast_to(self.clamp_rotation, rotations.shape[:-3] + (1, 3, 3))
        return np.concatenate([clamp, rotations[..., :-1, :, :]], axis=-3)

    def joint_rotation_vectors(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3) log(R_{i-1}^T R_i): each joint's turn, in either segment's body frame
        (the axis of a rotation is fixed by it)."""
        prev = self._previous(rotations)
        return so3_log(np.swapaxes(prev, -1, -2) @ rotations)

    def curvature(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3) body-frame kappa at the joints, 1/m (kappa_3 the twist)."""
        return self.joint_rotation_vectors(rotations) / self.grid.joint_lengths[:, None]

    def joint_frames(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3, 3) each joint's frame, the geodesic midpoint of its two segments'."""
        u = self.joint_rotation_vectors(rotations)
        return self._previous(rotations) @ so3_exp(0.5 * u)

    def centreline(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n+1, 3) joint positions (x, y, z), m, row 0 the clamp."""
        steps = self.grid.ds * rotations[..., :, :, 2]
        zero = np.zeros(steps.shape[:-2] + (1, 3))
        return np.concatenate([zero, np.cumsum(steps, axis=-2)], axis=-2)

    # -- moments ---------------------------------------------------------------------------
    def _muscle_lines(self, kappa: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Each muscle's line at each joint, (..., N, n) arrays (a, b, lambda): its tangent in
        the body frame is (e_3 + kappa x r_j) / lambda = (a_j e_3 + b_j t_j) / lambda with
        r_j its position, a_j = 1 - d_j kappa . n_j (its axial stretch from bending),
        b_j = d_j kappa_3 (its lean around the backbone from twist) and t_j the section's
        tangential direction at it; lambda = sqrt(a^2 + b^2) is its stretch."""
        proj = np.einsum("...ia,ja->...ji", kappa, self._dirs)  # kappa . n_j
        a = 1.0 - self._d * proj
        b = self._d * kappa[..., None, :, 2]
        return a, b, np.sqrt(a * a + b * b)

    def contraction(self, kappa: np.ndarray) -> np.ndarray:
        """(..., N, n): eps_j = max(1 - lambda_j, 0), the muscle line's own shortening; on a
        bend without twist exactly the planar eps = d max(kappa . n_j, 0) (computed as
        (1 - lambda^2)/(1 + lambda) so that it keeps its digits when small)."""
        proj = np.einsum("...ia,ja->...ji", kappa, self._dirs)
        a, b, lam = self._muscle_lines(kappa)
        x = self._d * proj
        return np.maximum((2.0 * x - x * x - b * b) / (1.0 + lam), 0.0)

    def actuator_matrix(self, kappa: np.ndarray) -> np.ndarray:
        """(..., n, 3, N) body-frame moment per effective Pa of each muscle at each joint,
        N m / Pa: M_act = B @ P_eff (linear in P for a given shape, as in the planar eq. l*).

        The tension F_j acts along the muscle's own line, so its moment about the centreline
        on the part beyond s is -F_j r_j x (e_3 + kappa x r_j) / lambda_j
        = F_j d_j (a_j n_j - b_j e_3) / lambda_j (r_j x e_3 = -d_j n_j; r_j x (kappa x r_j)
        = d_j^2 ((kappa . n_j) n_j + kappa_3 e_3)). Without twist a_j / lambda_j = 1: the
        planar moment F d. With twist the tension, leaning around the backbone, untwists it:
        -F d^2 kappa_3 / lambda, a torsional stiffness F d^2 (up to 9e-4 N m^2 on the planar
        curl at 30 kPa, where F <= 2.8 N: 12 x the silicone's G J_t; docs/model.md) that a
        couple along n_j alone would miss."""
        mc = self.muscles
        a, b, lam = self._muscle_lines(kappa)
        factor = muscle_shape_factor(self.contraction(kappa), mc.a, mc.b, mc.eps_max,
                                     self.slack)  # (..., N, n)
        per = self._moment_per_pa * factor / lam  # (..., N, n)
        inplane = np.einsum("...ji,ja->...iaj", per * a, self._dirs)
        inplane[..., 2, :] -= np.swapaxes(per * b, -1, -2)
        return inplane

    def gravity_moment(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3) world-frame G_i (3D-M2): the moment about joint i of the weight beyond
        it; with gravity along +z, G = H x e_z = (H_y, -H_x, 0), H_i = sum_{k>=i} g ds S_k t_k
        (the planar G_i is its x component, H_y = sum g ds S_k sin theta_k)."""
        t = rotations[..., :, :, 2]
        h = np.flip(np.cumsum(np.flip(self._gds[:, None] * t, axis=-2), axis=-2), axis=-2)
        return np.stack([h[..., 1], -h[..., 0], np.zeros_like(h[..., 0])], axis=-1)

    def _elastic_moment(self, kappa: np.ndarray, pressures_pa) -> np.ndarray:
        """(..., n, 3) K kappa - M_act: the derivative of the joints' energy density in kappa."""
        m_act = self.actuator_matrix(kappa) @ self.muscles.effective_pressures(pressures_pa)
        return self.stiffness * kappa - m_act

    def _gravity_body(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3) R_i^T G_i: the weight's moment about joint i in segment i's frame."""
        return np.einsum("...iba,...ib->...ia", rotations, self.gravity_moment(rotations))

    def residual(self, rotations: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """(..., n, 3) the moment imbalance at each joint (3D-M1) in segment i's body frame,
        N m; zero at equilibrium. On a planar shape component 1 is minus core.models' R.

        The elastic and muscle moment K kappa - M_act is carried into segment i's frame by
        the inverse left Jacobian of SO(3) at the joint's turn u_i (= I - u^/2 + O(u^2), a
        half turn back from the joint's midpoint, the physical reading): with it r is exactly
        the derivative of the energy (``energy``) with respect to a turn of joint i, so
        equilibria are the energy's stationary points, Newton's matrix is its Hessian, and
        the statics can tell a stable equilibrium from an unstable one. A turn about one
        axis leaves vectors along it alone: the planar residual comes out unchanged."""
        kappa = self.curvature(rotations)
        u = kappa * self.grid.joint_lengths[:, None]
        moment = np.einsum("...ab,...b->...a", left_jacobian_inverse(u),
                           self._elastic_moment(kappa, pressures_pa))
        return moment - self._gravity_body(rotations)

    def energy(self, rotations: np.ndarray, pressures_pa: np.ndarray) -> np.ndarray:
        """(...,) J: bending and twist, the muscles' work potential and the weight's.

        Muscle j's tension F_j(eps) depends on its stretch lambda alone, so its potential per
        length of rod is W_j = P A_j int_1^lambda f(1 - mu) d mu (f the law's factor): its
        kappa-derivative is -M_act,j, which makes the model conservative."""
        kappa = self.curvature(rotations)
        elastic = 0.5 * np.sum(self.stiffness * kappa * kappa, axis=-1)  # (..., n)
        _, _, lam = self._muscle_lines(kappa)  # (..., N, n)
        mc = self.muscles
        lam_lim = 1.0 - self._eps_limit
        f_lim = mc.a * lam_lim**2 - mc.b
        if self.slack:
            f_lim = np.maximum(f_lim, 0.0)

        def cubic(x):  # int_1^x (a mu^2 - b) d mu
            return mc.a * (x**3 - 1.0) / 3.0 - mc.b * (x - 1.0)

        w = np.where(lam >= 1.0, (mc.a - mc.b) * (lam - 1.0),
                     np.where(lam >= lam_lim, cubic(lam),
                              cubic(lam_lim) + f_lim * (lam - lam_lim)))
        p_eff = self.muscles.effective_pressures(pressures_pa)
        per = (mc.force_per_pa * mc.span(self.grid.s_joints)) * p_eff[:, None]  # (N, n)
        muscle = np.sum(per * w, axis=-2)
        joints = np.sum(self.grid.joint_lengths * (elastic + muscle), axis=-1)
        # The weight at the segments' centres: -m g z.
        centres = self.centreline(rotations)[..., :-1, 2] + 0.5 * self.grid.ds * \
            rotations[..., :, 2, 2]
        weight = -self.segment_mass_kg * self.rig.rod.gravity_m_s2 * np.sum(centres, axis=-1)
        return joints + weight

    def actual_input(self, rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The affine map P_eff -> l = l0 + B P_eff of eq. (l*) in 3D, l = -r / (rho J) in
        segment i's frame at joint i, in the paper's 1/(rho J) scaling: (l0 (n, 3),
        B (n, 3, N))."""
        kappa = self.curvature(rotations)
        jl = left_jacobian_inverse(kappa * self.grid.joint_lengths[:, None])
        l0 = -(np.einsum("...ab,...b->...a", jl, self.stiffness * kappa)
               - self._gravity_body(rotations)) / self.rho_j
        return l0, (jl @ self.actuator_matrix(kappa)) / self.rho_j

    def joint_turns(self, rotations: np.ndarray) -> np.ndarray:
        """(..., n, 3, 3) Q_i = R_{i-1}^T R_i, the relative rotations the statics moves."""
        return np.swapaxes(self._previous(rotations), -1, -2) @ rotations

    def compose(self, turns: np.ndarray) -> np.ndarray:
        """Segment rotations from the joints' turns: R_k = R_clamp Q_0 ... Q_k."""
        out = np.empty_like(turns)
        acc = np.broadcast_to(self.clamp_rotation, turns.shape[:-3] + (3, 3))
        for k in range(turns.shape[-3]):
            acc = acc @ turns[..., k, :, :]
            out[..., k, :, :] = acc
        return out

    def turn_joints(self, rotations: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """The shape with each joint turned further by eta_i (segment i's frame): Q_i exp(eta_i).
        Each Q_i is rebuilt from its rotation vector, which projects it onto SO(3): composed as
        they come, the round-off of R_{i-1}^T R_i grew 20-fold per solver step."""
        return self.compose(so3_exp(self.joint_rotation_vectors(rotations)) @ so3_exp(eta))

    def residual_jacobian(self, rotations: np.ndarray, pressures_pa: np.ndarray,
                          h: float = 1e-6) -> np.ndarray:
        """d r / d eta, (3n, 3n): eta the joints' turns Q_i exp(eta_i), which turn the whole
        part beyond joint i rigidly about it (R_k -> R_i exp(eta) R_i^T R_k for k >= i); by
        central differences, every perturbation in one batched residual. At an equilibrium
        it is the energy's Hessian."""
        n = self.grid.n
        m = 3 * n
        basis = np.zeros((m, n, 3))
        basis.reshape(m, m)[np.arange(m), np.arange(m)] = h
        joint = np.repeat(np.arange(n), 3)
        beyond = (np.arange(n)[None, :] >= joint[:, None])[:, :, None, None]  # (m, n, 1, 1)
        axes = np.tile(np.eye(3) * h, (n, 1))  # (m, 3)
        r_i = rotations[joint]  # (m, 3, 3)
        out = []
        for sign in (1.0, -1.0):
            turn = r_i @ so3_exp(sign * axes) @ np.swapaxes(r_i, -1, -2)  # world, (m, 3, 3)
            out.append(np.where(beyond, turn[:, None] @ rotations[None], rotations[None]))
        r = self.residual(np.concatenate(out), pressures_pa).reshape(2, m, m)
        return ((r[0] - r[1]) / (2.0 * h)).T


def left_jacobian_inverse(u: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) J_l^{-1}(u) = I - u^/2 + (1/t^2 - (1 + cos t)/(2 t sin t)) u^2,
    t = |u|; the transpose of the right Jacobian's inverse, which maps a joint's extra turn to
    the change of its rotation vector. Series below 1e-4 rad (the coefficient -> 1/12)."""
    t2 = np.sum(u * u, axis=-1)
    t = np.sqrt(t2)
    small = t < 1e-4
    ts = np.where(small, 1.0, t)
    coef = np.where(small, 1.0 / 12.0 + t2 / 720.0,
                    1.0 / (ts * ts) - (1.0 + np.cos(ts)) / (2.0 * ts * np.sin(ts)))
    k = hat(u)
    return np.eye(3) - 0.5 * k + coef[..., None, None] * (k @ k)


# -- statics -----------------------------------------------------------------------------------
# -- frames along the rod (here, not in core/plant_elastica3d.py: no PyElastica needed) ---
def slerp_profile(s_from: np.ndarray, rot: np.ndarray, s_query: np.ndarray) -> np.ndarray:
    """Rotations at ``s_query`` by geodesic interpolation between the frames ``rot`` (k, 3, 3)
    at increasing arc lengths ``s_from``, held at the end frames beyond them (np.interp's
    rule: on a planar shape this is the planar plant's theta on its grid, to round-off)."""
    idx = np.clip(np.searchsorted(s_from, s_query, side="right") - 1, 0, len(s_from) - 2)
    r0, r1 = rot[idx], rot[idx + 1]
    t = np.clip((s_query - s_from[idx]) / (s_from[idx + 1] - s_from[idx]), 0.0, 1.0)
    u = so3_log(np.swapaxes(r0, -1, -2) @ r1)
    return r0 @ so3_exp(t[:, None] * u)


def _min_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The rotation by the smallest angle taking unit vector ``a`` onto unit ``b``
    (Rodrigues: I + [v]x + [v]x^2 / (1 + c), v = a x b, c = a . b). For opposite vectors
    (no unique one) a half turn about an axis normal to ``a``."""
    v = np.cross(a, b)
    c = float(a @ b)
    if c < -1.0 + 1e-12:
        n = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return so3_exp(math.pi * n / np.linalg.norm(n))
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + (k @ k) / (1.0 + c)


def transport_frames(clamp: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """(k, 3, 3) frames along ``tangents`` (k, 3), unit: the clamp's frame (3, 3) carried by
    parallel transport (each step the minimal rotation from the previous tangent, the clamp's
    third column first, to the next). Frame i's third column is tangent i; its twist about it
    is the rotation-minimising one (none added), not observed."""
    r = np.asarray(clamp, float)
    prev = r[:, 2]
    out = np.empty((len(tangents), 3, 3))
    for i, t in enumerate(np.asarray(tangents, float)):
        t = t / np.linalg.norm(t)
        r = _min_rotation(prev, t) @ r
        out[i] = r
        prev = t
    return out


def frames_at(grid: Grid, rotations: np.ndarray, clamp: np.ndarray,
              s_query: np.ndarray | None = None) -> np.ndarray:
    """Frames at arc lengths ``s_query`` (default the markers) from the segment rotations
    (n, 3, 3) on ``grid``: the 3D ``core.kinematics.theta_at`` (the clamp's frame at s = 0,
    geodesic interpolation between centres, the tip half a segment along the last turn). On a
    planar shape it is R_x(-theta_at)."""
    s_query = grid.marker_s_m if s_query is None else np.asarray(s_query, float)
    rot = np.asarray(rotations, float)
    if rot.shape != (grid.n, 3, 3) or np.shape(clamp) != (3, 3):
        raise ValueError(f"need ({grid.n}, 3, 3) rotations and a (3, 3) clamp frame, got "
                         f"{rot.shape} and {np.shape(clamp)}")
    if np.any(s_query < 0) or np.any(s_query > grid.length_m):
        raise ValueError(f"arc lengths must lie in [0, {grid.length_m}] m")
    tip = rot[-1] @ so3_exp(0.5 * so3_log(np.swapaxes(rot[-2], -1, -2) @ rot[-1]))
    s = np.concatenate([[0.0], grid.s_nodes, [grid.length_m]])
    return slerp_profile(s, np.concatenate([clamp[None], rot, tip[None]]), s_query)


class Statics3DError(RuntimeError):
    """Newton did not converge."""


@dataclass(frozen=True)
class StaticShape3D:
    """An equilibrium in 3D: the segments' rotations, the centreline and the curvature, and
    whether it is stable (the energy's Hessian positive definite)."""

    pressures_pa: tuple[float, ...]
    rotations: np.ndarray  # (n, 3, 3) body -> world, at segment centres
    points_m: np.ndarray  # (n+1, 3) joint positions (x, y, z), m
    curvature: np.ndarray  # (n, 3) body-frame kappa at the joints, 1/m
    iterations: int
    residual_n_m: float
    # The Hessian's smallest eigenvalue, N m / rad: > 0 stable, < 0 a saddle (the arm would
    # leave it), ~ 0 at a fold of the load path.
    min_stiffness_n_m: float = float("nan")
    # Continuation steps at which the shape left its branch (a fold: the arm snaps).
    snaps: int = 0

    @property
    def tip_m(self) -> np.ndarray:
        return self.points_m[-1]

    @property
    def tangents(self) -> np.ndarray:
        return self.rotations[:, :, 2]

    @property
    def stable(self) -> bool:
        return bool(self.min_stiffness_n_m > 0.0)


def _newton(model: Rod3DModel, rot: np.ndarray, p: np.ndarray, tol: float,
            max_iter: int) -> tuple[np.ndarray, int, float, bool]:
    """Newton on the joints' turns from ``rot``, backtracking on |r|_2 (Newton's direction
    descends it; the planar solver's max-norm need not fall along it). It converges to any
    regular equilibrium, stable or not: the planar rig's curled shapes are saddles in 3D
    (docs/model.md) and must still be found. Returns (rotations, iterations, max |r|,
    converged); a line search that cannot progress is a failure."""
    r = model.residual(rot, p).reshape(-1)
    norm, merit = float(np.max(np.abs(r))), float(r @ r)
    for it in range(1, max_iter + 1):
        if norm < tol:
            return rot, it - 1, norm, True
        step = _capped(rot, np.linalg.solve(model.residual_jacobian(rot, p), -r))
        alpha = 1.0
        while True:
            cand = model.turn_joints(rot, alpha * step)
            r_c = model.residual(cand, p).reshape(-1)
            m_c = float(r_c @ r_c)
            if m_c < merit:
                break
            alpha *= 0.5
            if alpha < 1e-3:
                return rot, it, norm, False
        rot, r, merit = cand, r_c, m_c
        norm = float(np.max(np.abs(r)))
    return rot, max_iter, norm, norm < tol


def _capped(rot: np.ndarray, step: np.ndarray) -> np.ndarray:
    """As the planar statics: a step should not turn a segment by more than ~0.5 rad
    (segment k turns by the sum of its joints' turns, in the world frame)."""
    step = step.reshape(rot.shape[0], 3)
    world = np.cumsum(np.einsum("kab,kb->ka", rot, step), axis=0)
    big = float(np.max(np.linalg.norm(world, axis=-1)))
    return step * (0.5 / big) if big > 0.5 else step


def _descend(model: Rod3DModel, rot: np.ndarray, p: np.ndarray, tol: float,
             max_iter: int) -> tuple[np.ndarray, int]:
    """Where Newton stalls (a fold of the load path: the branch ends), slide down the energy
    as the arm would snap: the Hessian shifted to be positive definite (Levenberg), Armijo on
    the energy, until |r| is small enough for Newton to finish. r is the energy's gradient
    (``Rod3DModel.residual``), so every step descends; the end is a stable equilibrium's
    neighbourhood unless the descent stops on a saddle, which Newton then reports."""
    r = model.residual(rot, p).reshape(-1)
    e = float(model.energy(rot, p))
    for it in range(1, max_iter + 1):
        if float(np.max(np.abs(r))) < max(1e3 * tol, 1e-7):
            return rot, it - 1
        jac = model.residual_jacobian(rot, p)
        sym = 0.5 * (jac + jac.T)
        w = np.linalg.eigvalsh(sym)
        shift = max(0.0, -w[0]) + 1e-3 * max(abs(w[-1]), 1e-12)
        step = _capped(rot, np.linalg.solve(sym + shift * np.eye(sym.shape[0]), -r))
        slope = float(step.reshape(-1) @ r)
        alpha = 1.0
        while True:
            cand = model.turn_joints(rot, alpha * step)
            e_c = float(model.energy(cand, p))
            if e_c <= e + 1e-4 * alpha * slope:
                break
            alpha *= 0.5
            if alpha < 1e-8:
                return rot, it
        rot, e = cand, e_c
        r = model.residual(rot, p).reshape(-1)
    return rot, max_iter


class Statics3D:
    """The 3D equilibrium for given pressures: Newton with a step cap and a backtracking
    line search (an energy descent past folds), continuation in the load (steps <= 10 kPa,
    uniform in sqrt P), as core/statics.py; each shape says whether it is stable
    (``StaticShape3D.stable``).
    ``slack_muscles`` as StaticsSolver's: False, the plants' law (the shape the arm takes)."""

    def __init__(self, rig: RigParams, layout: MuscleLayout3D | None = None,
                 n_nodes: int | None = None, *, rod3d: Rod3DParams | None = None,
                 tol_n_m: float = 1e-11, max_pressure_step_pa: float = 10e3,
                 max_iter: int = 60, slack_muscles: bool = False) -> None:
        self.rig = rig
        self.model = Rod3DModel(rig, layout, n_nodes, rod3d=rod3d, slack_muscles=slack_muscles)
        self.tol = tol_n_m
        self.max_dp = max_pressure_step_pa
        self.max_iter = max_iter

    def _check(self, pressures_pa) -> np.ndarray:
        p = np.asarray(pressures_pa, dtype=float)
        n = self.model.n_muscles
        if p.shape != (n,) or not np.all(np.isfinite(p)):
            raise ValueError(f"pressures must be {n} finite numbers (one per muscle), got "
                             f"{pressures_pa!r}")
        pmax = np.array(self.rig.max_pressures_pa)
        if np.any(p < 0) or np.any(p > pmax + 1e-9):
            raise ValueError(f"pressures {np.round(p / 1e3, 3).tolist()} kPa outside [0, "
                             f"{np.round(pmax / 1e3, 3).tolist()}] kPa")
        return p

    def straight(self) -> np.ndarray:
        """(n, 3, 3) every segment at the clamp's rotation: the unloaded start."""
        return np.broadcast_to(self.model.clamp_rotation, (self.model.grid.n, 3, 3)).copy()

    def settle(self, shape: StaticShape3D, kick_rad: float = 1e-3,
               max_kicks: int = 4) -> StaticShape3D:
        """From an unstable equilibrium (a saddle: ``not shape.stable``) to where the arm
        would go: a small kick along the Hessian's most negative direction, then down the
        energy and Newton, until the equilibrium is stable; a stable ``shape`` comes back
        as it is. Each kick counts as a snap."""
        p = self._check(shape.pressures_pa)
        rot, out, total = shape.rotations, shape, 0
        for _ in range(max_kicks):
            if out.stable:
                return out
            jac = self.model.residual_jacobian(rot, p)
            w, v = np.linalg.eigh(0.5 * (jac + jac.T))
            mode = v[:, 0].reshape(-1, 3)
            # The largest joint turn of the kick is kick_rad.
            mode = mode * (kick_rad / float(np.max(np.linalg.norm(mode, axis=-1))))
            kicked = self.model.turn_joints(rot, mode)
            slid, its = _descend(self.model, kicked, p, self.tol, 20 * self.max_iter)
            total += its
            rot, its, norm, ok = _newton(self.model, slid, p, self.tol, self.max_iter)
            total += its
            if not ok:
                raise Statics3DError(f"settling at {np.round(p / 1e3, 2).tolist()} kPa did "
                                     f"not converge (residual {norm:.2e} N m)")
            out = self._shape(p, rot, out.iterations + total, norm, out.snaps + 1)
        return out

    def _shape(self, p: np.ndarray, rot: np.ndarray, iterations: int, norm: float,
               snaps: int) -> StaticShape3D:
        jac = self.model.residual_jacobian(rot, p)
        return StaticShape3D(
            pressures_pa=tuple(float(v) for v in p),
            rotations=rot,
            points_m=self.model.centreline(rot),
            curvature=self.model.curvature(rot),
            iterations=iterations,
            residual_n_m=norm,
            min_stiffness_n_m=float(np.linalg.eigvalsh(0.5 * (jac + jac.T))[0]),
            snaps=snaps,
        )

    def solve(self, pressures_pa, rotations0: np.ndarray | None = None,
              p0: np.ndarray | None = None) -> StaticShape3D:
        """Equilibrium at ``pressures_pa`` (N,), by continuation from (rotations0, p0)
        (default: straight at zero pressure)."""
        p = self._check(pressures_pa)
        n_m = self.model.n_muscles
        if rotations0 is None:
            rot, p_from = self.straight(), np.zeros(n_m)
        else:
            rot = np.array(rotations0, dtype=float)
            p_from = np.zeros(n_m) if p0 is None else np.asarray(p0, dtype=float)
        root_from, root_to = np.sqrt(p_from), np.sqrt(p)
        # Continuation uniform in sqrt(P) (most of the shape change is at low pressure), in
        # steps of at most max_dp. A step whose Newton fails is halved and retried from the
        # last equilibrium; where halving does not help (a fold of the load path: the branch
        # ends, as a bent rod's out-of-plane twist runs away on three muscles at a few kPa),
        # a long descent from the last equilibrium at the stalled load finds where the arm
        # would snap to, and the shape counts a snap.
        h0 = 1.0 / max(1, int(np.ceil(np.max(np.abs(p - p_from)) / self.max_dp)))
        t, h, total, norm, snaps = 0.0, h0, 0, np.inf, 0
        while t < 1.0:
            t_next = min(1.0, t + h)
            pk = (root_from + (root_to - root_from) * t_next) ** 2
            cand, its, norm_k, ok = _newton(self.model, rot, pk, self.tol, self.max_iter)
            total += its
            if not ok and h < h0 / 64:
                slid, its = _descend(self.model, rot, pk, self.tol, 20 * self.max_iter)
                total += its
                cand, its, norm_k, ok = _newton(self.model, slid, pk, self.tol, self.max_iter)
                total += its
                snaps += int(ok)
                if not ok:
                    raise Statics3DError(
                        f"3D statics did not converge at {np.round(p / 1e3, 2).tolist()} "
                        f"kPa (stalled at {np.round(pk / 1e3, 3).tolist()} kPa, residual "
                        f"{norm_k:.2e} N m)")
            if ok:
                rot, t, norm = cand, t_next, norm_k
                h = min(h0, 2.0 * h)
            else:
                h *= 0.5
        return self._shape(p, rot, total, norm, snaps)

