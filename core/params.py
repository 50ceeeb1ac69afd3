"""Rig parameters: frozen dataclasses in SI units, loadable from a TOML rig file.

Defaults are the paper's Table 1 (rho, E, A_c, J_x, L) and section IV (d = 1.8 cm, r0 = 1.5 cm,
fabric cut on a 45 degree bias). Every dataclass checks itself in ``__post_init__`` so that a bad
value is refused where it is made, with a message naming the field and the rule.

In a rig file a field whose SI name contains ``_rad`` may instead be given with ``_deg``, and
one containing ``_pa`` with ``_kpa`` (``slew_rate_kpa_s``); the loader converts at this edge
and nowhere else.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

__all__ = [
    "RigError",
    "RodParams",
    "Rod3DParams",
    "MuscleParams",
    "GridParams",
    "PlantParams",
    "RegulatorParams",
    "CameraParams",
    "VisionParams",
    "BoardParams",
    "ControllerParams",
    "StereoParams",
    "RigParams",
    "load_rig",
    "read_rig_tables",
    "rig_from_dict",
    "rig_to_dict",
    "DEFAULT_RIG_PATH",
    "MAX_MUSCLES",
]



def _rigs_dir() -> Path:
    """The shipped rig files: a wheel's package data (core/rigs, through importlib.resources),
    else the source tree's top-level rigs/."""
    from importlib import resources

    packaged = Path(str(resources.files(__package__ or "core") / "rigs"))
    return packaged if packaged.is_dir() else Path(__file__).resolve().parent.parent / "rigs"


DEFAULT_RIG_PATH = _rigs_dir() / "sim.toml"


class RigError(ValueError):
    """A rig file or parameter set that breaks a rule; the message names the key and the rule."""


def _positive(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise RigError(f"{owner}.{name} must be a positive finite number, got {value!r}")


def _non_negative(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
        raise RigError(f"{owner}.{name} must be a non-negative finite number, got {value!r}")


def _finite(owner: str, name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise RigError(f"{owner}.{name} must be a finite number, got {value!r}")


@dataclass(frozen=True)
class RodParams:
    """The silicone backbone (paper Table 1) and its clamp."""

    length_m: float = 0.3
    density_kg_m3: float = 1070.0
    youngs_modulus_pa: float = 90e3
    area_m2: float = 1.68e-4
    second_moment_m4: float = 1.2e-9
    # Tangent angle at the clamp, from the downward vertical (docs/conventions.md).
    clamp_angle_rad: float = 0.0
    gravity_m_s2: float = 9.81

    def __post_init__(self) -> None:
        for name in ("length_m", "density_kg_m3", "youngs_modulus_pa", "area_m2",
                     "second_moment_m4"):
            _positive("rod", name, getattr(self, name))
        _non_negative("rod", "gravity_m_s2", self.gravity_m_s2)
        _finite("rod", "clamp_angle_rad", self.clamp_angle_rad)
        if abs(self.clamp_angle_rad) > math.pi / 2:
            raise RigError("rod.clamp_angle_rad must lie within [-pi/2, pi/2]")

    @property
    def bending_stiffness_n_m2(self) -> float:
        """EJ, N m^2."""
        return self.youngs_modulus_pa * self.second_moment_m4

    @property
    def weight_per_length_n_m(self) -> float:
        """w = rho A g, N/m."""
        return self.density_kg_m3 * self.area_m2 * self.gravity_m_s2

    @property
    def rotational_inertia_kg_m(self) -> float:
        """rho J_x, kg m: the paper's scaling of l (eq. l*)."""
        return self.density_kg_m3 * self.second_moment_m4


@dataclass(frozen=True)
class MuscleParams:
    """One fabric sPAM (section III-B), modelled as an ideal McKibben actuator.

    ``side`` is +1 for a muscle that bends the rod toward +theta (the paper's muscle 1) and -1
    for one that bends it toward -theta; the muscle acts on the joints of its span
    [``span_start_m``, ``span_end_m``] only (a section's muscle). ``force_scale`` and
    ``dead_zone_pa`` are calibration knobs (issue 8): the force is
    ``force_scale * pi r0^2 max(P - dead_zone, 0) [a(1-eps)^2 - b]``.
    """

    name: str = "muscle1"
    side: int = 1
    radius_m: float = 0.015
    braid_angle_rad: float = math.radians(45.0)
    offset_m: float = 0.018
    span_start_m: float = 0.0
    span_end_m: float = 0.3
    max_pressure_pa: float = 30e3
    force_scale: float = 1.0
    dead_zone_pa: float = 0.0
    # Issue 38: the muscle's angle phi around the backbone (rad, from body axis 1 toward axis
    # 2: the bend it makes points that way). None: the planar rig's reading, phi = side x 90
    # deg. A rig whose muscles leave the plane (3 or 4 around the backbone) is a 3D rig.
    angle_rad: float | None = None

    def __post_init__(self) -> None:
        owner = f"muscles[{self.name}]"
        if self.side not in (1, -1):
            raise RigError(f"{owner}.side must be +1 or -1, got {self.side!r}")
        if self.angle_rad is not None:
            if isinstance(self.angle_rad, bool) or not isinstance(self.angle_rad, int | float) \
                    or not math.isfinite(self.angle_rad):
                raise RigError(f"{owner}.angle_rad must be a finite number (or angle_deg), got "
                               f"{self.angle_rad!r}")
            # One angle per direction, in (-pi, pi].
            wrapped = math.pi - (math.pi - float(self.angle_rad)) % (2 * math.pi)
            object.__setattr__(self, "angle_rad", wrapped)
            if abs(abs(math.sin(wrapped)) - 1.0) < 1e-9 and math.copysign(1, math.sin(wrapped)) \
                    != self.side:
                raise RigError(f"{owner}: angle {math.degrees(wrapped):g} deg bends toward "
                               f"side {-self.side:+d}, but side = {self.side:+d}")
        for name in ("radius_m", "offset_m", "max_pressure_pa", "force_scale"):
            _positive(owner, name, getattr(self, name))
        _non_negative(owner, "span_start_m", self.span_start_m)
        _non_negative(owner, "dead_zone_pa", self.dead_zone_pa)
        if not self.span_end_m > self.span_start_m:
            raise RigError(f"{owner}.span_end_m must be greater than span_start_m")
        if not (0.0 < self.braid_angle_rad < math.pi / 2):
            raise RigError(f"{owner}.braid_angle_rad must lie in (0, 90) degrees")
        # A McKibben muscle pulls only while a > b at zero contraction, i.e. 3 cos^2 > 1:
        # alpha0 < arccos(1/sqrt 3) = 54.7 deg. A larger braid angle makes it push.
        if self.coefficient_a <= self.coefficient_b:
            raise RigError(
                f"{owner}.braid_angle_rad = {math.degrees(self.braid_angle_rad):.1f} deg makes "
                "the muscle push (a <= b); it must be below 54.7 deg"
            )

    @property
    def phi_rad(self) -> float:
        """The angle around the backbone (``angle_rad``, or the planar side x 90 deg)."""
        return self.angle_rad if self.angle_rad is not None else self.side * math.pi / 2

    @property
    def in_plane(self) -> bool:
        """Whether the muscle bends the rod in the planar rig's plane (phi = +-90 deg)."""
        return abs(abs(math.sin(self.phi_rad)) - 1.0) < 1e-9

    @property
    def coefficient_a(self) -> float:
        """a = 3 / tan^2(alpha0)."""
        return 3.0 / math.tan(self.braid_angle_rad) ** 2

    @property
    def coefficient_b(self) -> float:
        """b = 1 / sin^2(alpha0)."""
        return 1.0 / math.sin(self.braid_angle_rad) ** 2

    @property
    def max_contraction(self) -> float:
        """eps_max = 1 - sqrt(b/a): the contraction at which the force vanishes."""
        return 1.0 - math.sqrt(self.coefficient_b / self.coefficient_a)

    @property
    def area_m2(self) -> float:
        return math.pi * self.radius_m**2


def _default_markers() -> tuple[float, ...]:
    return tuple(round(0.03 * (i + 1), 6) for i in range(10))


@dataclass(frozen=True)
class GridParams:
    """The discretisation of s in [0, L].

    theta lives at ``n_nodes`` segment centres s_k = (k + 1/2) L / n_nodes (docs/model.md);
    the ten markers sit at ``marker_s_m``.
    """

    n_nodes: int = 30
    marker_s_m: tuple[float, ...] = field(default_factory=_default_markers)

    def __post_init__(self) -> None:
        if not (isinstance(self.n_nodes, int) and 4 <= self.n_nodes <= 400):
            raise RigError(f"grid.n_nodes must be an integer in [4, 400], got {self.n_nodes!r}")
        object.__setattr__(self, "marker_s_m", tuple(float(s) for s in self.marker_s_m))
        if len(self.marker_s_m) < 3:
            raise RigError("grid.marker_s_m needs at least three markers")
        if any(b <= a for a, b in zip(self.marker_s_m, self.marker_s_m[1:], strict=False)):
            raise RigError("grid.marker_s_m must be strictly increasing")


@dataclass(frozen=True)
class RegulatorParams:
    """A QB3 proportional regulator as the sim sees it: first-order lag, slew limit, noise."""

    time_constant_s: float = 0.15
    slew_rate_pa_s: float = 100e3
    sensor_noise_pa: float = 50.0
    max_pressure_pa: float = 30e3

    def __post_init__(self) -> None:
        for name in ("time_constant_s", "slew_rate_pa_s", "max_pressure_pa"):
            _positive("regulator", name, getattr(self, name))
        _non_negative("regulator", "sensor_noise_pa", self.sensor_noise_pa)


@dataclass(frozen=True)
class PlantParams:
    """The digital twin's physics beyond the controller's model (docs/model.md, section plant)."""

    joint_damping_n_m_s: float = 1e-2
    # Joint damping 1e-2 (was 1e-3) and drag per unit length 1.0 (was 0.5): backward Euler at
    # 33 ms used to add damping growing with frequency (~ w^2 h / 2, as joint damping does);
    # once the stepping stopped doing so, the old values left the 30 Hz P-form loop whipping
    # (docs/model.md, "Plant"). The arm's true damping is not measured.
    air_damping_n_s_m2: float = 1.0
    max_step_s: float = 0.034
    # The plant's time stepping: a period is sub-stepped until BDF2's local error estimate of
    # theta per sub-step is below this (core/plant.py, docs/model.md "Plant").
    step_error_rad: float = 1e-4
    # Relative perturbations a seed may draw (experiments: "small parameter perturbations").
    youngs_modulus_scale: float = 1.0
    muscle_force_scale: float = 1.0
    clamp_angle_offset_rad: float = 0.0
    # The Cosserat plant's shear (G A) and stretch (E A) stiffness as multiples of the
    # silicone's own (core/plant_elastica.py; the chain and the paper's model are Kirchhoff:
    # unshearable, inextensible). 100: the arm's section is the backbone with two fabric
    # muscles bonded at +-d, which a shear of the silicone alone would have to slide, and the
    # silicone's own G A lets the rod shear by ~0.1 rad near the clamp under the muscles'
    # moments, the larger part of its gap to the statics (docs/model.md, "The Cosserat plant").
    shear_stiffness_scale: float = 100.0
    stretch_stiffness_scale: float = 100.0

    def __post_init__(self) -> None:
        for name in ("joint_damping_n_m_s", "air_damping_n_s_m2"):
            _non_negative("plant", name, getattr(self, name))
        for name in ("max_step_s", "step_error_rad", "youngs_modulus_scale",
                     "muscle_force_scale", "shear_stiffness_scale", "stretch_stiffness_scale"):
            _positive("plant", name, getattr(self, name))
        _finite("plant", "clamp_angle_offset_rad", self.clamp_angle_offset_rad)


@dataclass(frozen=True)
class CameraParams:
    """Pinhole camera looking at the arm's plane (docs/conventions.md, image frame).

    ``source`` is ``"sim"`` for the rendered camera, a device index (``"0"``), a URL or a video
    file path for the hardware rig. The calibration fields map pixels to the rod frame.
    """

    source: str = "sim"
    width_px: int = 1280
    height_px: int = 720
    fps: float = 30.0
    focal_px: float = 930.0
    distance_m: float = 0.5
    roll_rad: float = 0.0
    # Rod-frame point (y, z) on the optical axis.
    look_at_y_m: float = 0.0
    look_at_z_m: float = 0.13
    marker_diameter_m: float = 0.02
    latency_s: float = 0.0
    pixel_noise: float = 2.0
    blur_px: float = 0.0
    lighting_gradient: float = 0.0
    twist_rad: float = 0.0
    occluded_markers: tuple[int, ...] = ()
    seed: int = 0
    # Pixel -> rod-frame calibration (softarm vision calibrate). Empty clamp means "derive
    # from the camera model", which is exact for the sim camera.
    calib_clamp_px: tuple[float, ...] = ()
    calib_gravity_angle_rad: float = 0.0
    calib_scale_m_per_px: float = 0.0

    def __post_init__(self) -> None:
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 16 <= v <= 8192):
                raise RigError(f"camera.{name} must be an integer in [16, 8192], got {v!r}")
        for name in ("fps", "focal_px", "distance_m", "marker_diameter_m"):
            _positive("camera", name, getattr(self, name))
        for name in ("latency_s", "pixel_noise", "blur_px", "lighting_gradient",
                     "calib_scale_m_per_px"):
            _non_negative("camera", name, getattr(self, name))
        for name in ("roll_rad", "look_at_y_m", "look_at_z_m", "twist_rad",
                     "calib_gravity_angle_rad"):
            _finite("camera", name, getattr(self, name))
        object.__setattr__(self, "occluded_markers", tuple(int(i) for i in self.occluded_markers))
        object.__setattr__(self, "calib_clamp_px", tuple(float(v) for v in self.calib_clamp_px))
        if len(self.calib_clamp_px) not in (0, 2):
            raise RigError("camera.calib_clamp_px must be empty or [x_px, y_px]")


@dataclass(frozen=True)
class VisionParams:
    """Marker detection settings (core/vision)."""

    method: str = "contour"
    track_roi: bool = True
    min_markers: int = 10
    # HSV thresholds (OpenCV 0..255) of a marker pixel: coloured quadrants are saturated, the
    # white/grey background and the backbone are not.
    saturation_min: int = 90
    value_min: int = 40
    # A marker's orientation and the direction between its neighbours' centres may disagree
    # by this much before the orientation is distrusted (twist, a smeared quadrant).
    cross_check_rad: float = 0.35

    def __post_init__(self) -> None:
        if self.method not in ("contour", "hough"):
            raise RigError(f"vision.method must be 'contour' or 'hough', got {self.method!r}")
        if not isinstance(self.track_roi, bool):
            raise RigError("vision.track_roi must be true or false")
        if not (isinstance(self.min_markers, int) and 3 <= self.min_markers):
            raise RigError("vision.min_markers must be an integer >= 3")
        for name in ("saturation_min", "value_min"):
            v = getattr(self, name)
            if not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 254):
                raise RigError(f"vision.{name} must be an integer in [1, 254], got {v!r}")
        _positive("vision", "cross_check_rad", self.cross_check_rad)


@dataclass(frozen=True)
class BoardParams:
    """The pressure board: ``kind`` "sim" or "serial" (the Arduino, docs/protocol.md).

    The PWM <-> pressure map per channel is linear: pwm = pwm_zero + pressure * pwm_per_pa
    (``softarm board calibrate`` measures it). The QB3 monitor signal is read by the Arduino's
    10-bit ADC: pressure = (counts - monitor_zero_counts) * monitor_pa_per_count, from the QB3's
    monitor range and the divider (default: full scale 1023 counts = 50 kPa). ``port`` empty
    means "probe the serial ports for the banner". ``watchdog_s`` is the board's own watchdog
    (it vents and latches when no valid command came for that long); ``banner_timeout_s`` covers
    an Uno's reset on port open; ``reconnect_timeout_s`` bounds ``arm()``'s reconnect attempts.
    Keep the sketch's ``WATCHDOG_MIN_MS``/``WATCHDOG_MAX_MS`` (20 ms .. 5 s) in mind.
    """

    kind: str = "sim"
    port: str = ""
    baudrate: int = 115200
    timeout_s: float = 0.2
    watchdog_s: float = 0.5
    # One value per channel (channel i drives muscles[i]). Left empty, every channel takes the
    # default below; RigParams fills them to the rig's muscle count (``for_channels``).
    pwm_zero: tuple[float, ...] = ()
    pwm_per_pa: tuple[float, ...] = ()
    safe_pressure_pa: float = 0.0
    monitor_zero_counts: tuple[float, ...] = ()
    monitor_pa_per_count: tuple[float, ...] = ()
    banner_timeout_s: float = 2.5
    reconnect_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        if self.kind not in ("sim", "serial"):
            raise RigError(f"board.kind must be 'sim' or 'serial', got {self.kind!r}")
        for name in ("baudrate", "timeout_s", "watchdog_s"):
            _positive("board", name, getattr(self, name))
        _non_negative("board", "safe_pressure_pa", self.safe_pressure_pa)
        for name in _BOARD_CHANNEL_FIELDS:
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))
        if any(v <= 0 for v in self.pwm_per_pa):
            raise RigError("board.pwm_per_pa must be positive for every channel")
        for name in ("banner_timeout_s", "reconnect_timeout_s"):
            _positive("board", name, getattr(self, name))
        if not 0.02 <= self.watchdog_s <= 5.0:
            raise RigError("board.watchdog_s must lie in [0.02, 5] s (the firmware's range)")
        if any(not 0 <= v <= 1023 for v in self.monitor_zero_counts):
            raise RigError("board.monitor_zero_counts must lie in [0, 1023]")
        if any(v <= 0 for v in self.monitor_pa_per_count):
            raise RigError("board.monitor_pa_per_count must be positive for every channel")
        for i, v in enumerate(self.pwm_zero):
            if not 0 <= v <= 255:
                raise RigError(f"board.pwm_zero[{i}] must lie in [0, 255]")

    @property
    def n_channels(self) -> int:
        """Channels the per-channel tables describe (0 while any is still unfilled)."""
        lengths = {len(getattr(self, name)) for name in _BOARD_CHANNEL_FIELDS}
        return lengths.pop() if len(lengths) == 1 else 0

    def for_channels(self, n: int) -> BoardParams:
        """A copy whose per-channel tables have ``n`` entries: empty ones (or ones holding only
        the default) take the defaults; a table of another length is refused (the rig lists
        one muscle per channel)."""
        filled = {}
        for name, default in _BOARD_CHANNEL_FIELDS.items():
            values = getattr(self, name)
            # All defaults says nothing per channel (a rig copied with another muscle list).
            if not values or all(v == default for v in values):
                values = (default,) * n
            elif len(values) != n:
                raise RigError(f"board.{name} needs one value per channel ({n}, one per "
                               f"muscle), got {len(values)}")
            filled[name] = values
        return dataclasses.replace(self, **filled)


# The per-channel board tables and each one's default: duty 0 at 0 Pa, 255 at 30 kPa; the
# QB3 monitor's full scale 1023 counts = 50 kPa.
_BOARD_CHANNEL_FIELDS = {
    "pwm_zero": 0.0,
    "pwm_per_pa": 255.0 / 30e3,
    "monitor_zero_counts": 0.0,
    "monitor_pa_per_count": 50e3 / 1023,
}

# The most muscles (= board channels) a rig may list: the firmware's compile-time ceiling
# (firmware/softarm_board, N_CHANNELS <= 8).
MAX_MUSCLES = 8


@dataclass(frozen=True)
class ControllerParams:
    """The QP controller's configuration (section III, eq. programming)."""

    mode: str = "p"
    gain_lower_bound: float = 1e5
    # Fixed k_theta of the PD form, in the same 1/(rho J) scaling as the paper's gain bound.
    k_theta: float = 1e5
    gain_upper_ratio: float = 1e3
    # Tikhonov weights of the scaled QP (core/controller.py): gains toward k_bar, pressures
    # toward zero. They make the problem strongly convex; docs/model.md discusses the bias.
    # lambda 1e-2 (issue 34), chosen with the model correction on, on the end-clamped
    # Cosserat rod (seeds 0-2; reported on seeds 5-7 and the other plants, docs/results.md
    # "Issue 34"): Fig. 6 there 9/9 in 1.5-2.3 s against 1.9-2.4 s at 1e-3, the overshoot
    # 0.15-0.25 rad against 0.27-0.37. Without the correction 1e-2's gains held at k_bar stop
    # the loop short (issue 21 chose 1e-3 for that); the correction removes that offset.
    regularization: float = 1e-2
    pressure_regularization: float = 1e-5
    stop_error: float = 0.15
    rate_hz: float = 30.0
    max_pressure_pa: float = 30e3
    safe_pressure_pa: float = 0.0
    # Beyond the paper: estimate the model's moment error online while the arm holds and take
    # it out of l (core/model_correction.py), with l evaluated at a low-pass of the shape
    # (correction_shape_lowpass_s) unless model_shape_lowpass_s says otherwise. On by default
    # since issue 34: the P form's steady offset e = delta / (rho J k) under a model error
    # delta kept the end-clamped Cosserat rod at 0.23-0.33, 0/9 converged at 20-30 kPa
    # (docs/results.md "Issue 34"; stability and the wind-up rule: docs/model.md).
    model_correction: bool = True
    # Low-pass time constant of the shape the model's l is evaluated at (core/controller.py);
    # e_theta always uses the newest estimate. 0 = the paper's form (l at the newest shape).
    # The muscle law is convex and clipped near eps_max, so marker noise in the shape biases
    # the model's moment per Pa high (docs/results.md, "Why the pressure settles low").
    model_shape_lowpass_s: float = 0.0
    # The model correction's low-pass of the moment error, s (core/model_correction.py): slow
    # against the loop, so it acts as an integrator, and it averages the marker noise. 0.15 s
    # (issue 34, end-clamped rod, seeds 0-2, lambda 1e-3): Fig. 6 mean time 2.7 s against
    # 2.9 s at 0.25 s and 3.3 s at 0.5 s (the shape low-pass off in all three).
    correction_time_constant_s: float = 0.15
    # With the correction on and model_shape_lowpass_s = 0, l is evaluated at a low-pass of
    # the shape with this time constant, s (the noise's bias of l, docs/results.md section 3).
    # 0.05 s (issue 34, end-clamped rod, seeds 0-2): the final error 0.025-0.028 as at 0.15 s,
    # but 0.8 s sooner (Fig. 6 mean 2.5 s against 3.4 s: 0.15 s lags the model's l behind a
    # swinging arm); without it the trials end at 0.037-0.095 (the noise's bias of l).
    correction_shape_lowpass_s: float = 0.05
    # The arm counts as still (the correction updates) when the rms change of its smoothed
    # shape over 1/3 s (10 periods at 30 Hz) is below this, rad. 0.02 (issue 34, end-clamped
    # rod, seeds 0-2): the integrator starts sooner, Fig. 6 mean 1.9 s against 2.4 s at 0.01
    # (lambda 1e-2).
    correction_still_rad: float = 0.02
    # Wind-up (issue 34): the correction is a fault once its moment at any joint exceeds this
    # fraction of the muscles' authority (the largest moment one side's muscles give at
    # P_max, uncontracted: 0.38 N m on the paper's arm). A model that wrong is not corrected
    # but replaced (calibrated); the loop vents instead of driving the arm on it. 0.25
    # (0.095 N m): the end-clamped rod's +-25 % corners peak at 0.066 N m, the chain's at 0.023;
    # an arm with a fifth of the model's force asked for 20 kPa passes it (docs/results.md).
    correction_windup_ratio: float = 0.25
    # The L2 norm's term at the clamp joint (e = 0 there, so no gain absorbs it: the model's
    # moment balance at the clamp, which anchors the pressures; docs/model.md "The QP").
    # False drops it (the QP then fits the other joints only), for measuring what it does.
    clamp_term: bool = True

    def __post_init__(self) -> None:
        _non_negative("controller", "model_shape_lowpass_s", self.model_shape_lowpass_s)
        for name in ("model_correction", "clamp_term"):
            if not isinstance(getattr(self, name), bool):
                raise RigError(f"controller.{name} must be true or false")
        _non_negative("controller", "correction_shape_lowpass_s",
                      self.correction_shape_lowpass_s)
        for name in ("correction_time_constant_s", "correction_windup_ratio",
                     "correction_still_rad"):
            _positive("controller", name, getattr(self, name))
        if self.mode not in ("p", "pd"):
            raise RigError(f"controller.mode must be 'p' or 'pd', got {self.mode!r}")
        for name in ("gain_lower_bound", "k_theta", "stop_error", "rate_hz",
                     "max_pressure_pa", "regularization", "pressure_regularization"):
            _positive("controller", name, getattr(self, name))
        _non_negative("controller", "safe_pressure_pa", self.safe_pressure_pa)
        if not self.gain_upper_ratio > 1:
            raise RigError("controller.gain_upper_ratio must be > 1")


@dataclass(frozen=True)
class Rod3DParams:
    """What the third dimension adds to RodParams: the torsional stiffness G_s J_t.

    G_s = E / (2 (1 + nu)); silicone is nearly incompressible, nu = 0.5, so G_s = E/3. J_t is
    the torsion constant, ``torsion_factor`` x J: 2 J for a circular section (the polar
    moment); the backbone's real section is not printed (its A and J are not a circle's:
    a disc of A = 1.68e-4 m^2 has J = 2.2e-9 m^4, not 1.2e-9), so the factor is a parameter.
    The muscles apply no twisting moment (n_j lies in the section), so twist comes only from
    gravity on a shape bent out of one plane (docs/model.md measures how much)."""

    poisson_ratio: float = 0.5
    torsion_factor: float = 2.0
    # J about body axis 2 over J about axis 1 (the planar rig's bending axis, RodParams'
    # J): 1 for a round backbone (the rings' default). The paper's section is not printed;
    # a rectangle with its A and J is 9.3 x 18.1 mm, whose ratio would be 3.8.
    second_moment_ratio: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.second_moment_ratio) and self.second_moment_ratio > 0):
            raise RigError(f"rod3d.second_moment_ratio must be positive, got "
                             f"{self.second_moment_ratio!r}")
        if not (math.isfinite(self.poisson_ratio) and -1.0 < self.poisson_ratio <= 0.5):
            raise RigError(f"rod3d.poisson_ratio must lie in (-1, 0.5], got "
                             f"{self.poisson_ratio!r}")
        if not (math.isfinite(self.torsion_factor) and self.torsion_factor > 0):
            raise RigError(f"rod3d.torsion_factor must be positive, got "
                             f"{self.torsion_factor!r}")


@dataclass(frozen=True)
class StereoParams:
    """A 3D rig's two cameras (issue 38), the rig file's ``[stereo]`` table.

    ``sources``: camera 1's and camera 2's, each a device index (``"0"``), a URL or a recorded
    video's path, as ``camera.source`` (paths relative to the working directory); ``"sim"``
    for both on a sim rig (its renderer draws the two views). ``calibration``: the path of the
    pair's calibration (the JSON file ``StereoCalibration.save`` writes); empty on a sim rig
    means the sim's own pair (``render3d.sim_camera_pair``); a hardware rig needs one.
    ``max_skew_s``: the most two views' capture times may differ and still make one stereo
    frame (unsynchronised cameras at f Hz pair within half a period, 1/(2f): 17 ms at 30 Hz).
    The files are read when the cameras open, not here.
    """

    sources: tuple[str, ...] = ("sim", "sim")
    calibration: str = ""
    max_skew_s: float = 0.02

    def __post_init__(self) -> None:
        src = self.sources
        if not isinstance(src, tuple | list) or len(src) != 2:
            raise RigError(f"stereo.sources must list two cameras' sources (camera 1, camera "
                           f"2), got {src!r}")
        out = []
        for i, v in enumerate(src):
            if isinstance(v, int) and not isinstance(v, bool) and v >= 0:
                v = str(v)  # a device index written as a number
            if not isinstance(v, str) or not v.strip():
                raise RigError(f"stereo.sources[{i}] (camera {i + 1}) must be a device index "
                               f"(\"0\"), a URL, a video file's path or \"sim\", got {v!r}")
            out.append(v.strip())
        if ("sim" in out) and out != ["sim", "sim"]:
            raise RigError(f"stereo.sources: \"sim\" is both cameras' source or neither's, "
                           f"got {out}")
        object.__setattr__(self, "sources", tuple(out))
        if not isinstance(self.calibration, str):
            raise RigError(f"stereo.calibration must be a file path (a string), got "
                           f"{self.calibration!r}")
        object.__setattr__(self, "calibration", self.calibration.strip())
        if isinstance(self.max_skew_s, bool):
            raise RigError(f"stereo.max_skew_s must be a positive number of seconds, got "
                           f"{self.max_skew_s!r}")
        _positive("stereo", "max_skew_s", self.max_skew_s)
        if self.max_skew_s > 1.0:
            raise RigError(f"stereo.max_skew_s must be at most 1 s (two views that far apart "
                           f"are not one shape), got {self.max_skew_s!r}")

    @property
    def simulated(self) -> bool:
        """Both views are the sim's renderer's."""
        return self.sources == ("sim", "sim")


@dataclass(frozen=True)
class RigParams:
    """Everything a rig is: physics, grid, devices and controller defaults."""

    kind: str = "sim"
    name: str = "sim"
    rod: RodParams = field(default_factory=RodParams)
    muscles: tuple[MuscleParams, ...] = field(
        default_factory=lambda: (
            MuscleParams(name="muscle1", side=1),
            MuscleParams(name="muscle2", side=-1),
        )
    )
    grid: GridParams = field(default_factory=GridParams)
    plant: PlantParams = field(default_factory=PlantParams)
    regulator: RegulatorParams = field(default_factory=RegulatorParams)
    camera: CameraParams = field(default_factory=CameraParams)
    vision: VisionParams = field(default_factory=VisionParams)
    board: BoardParams = field(default_factory=BoardParams)
    controller: ControllerParams = field(default_factory=ControllerParams)
    # A 3D rig's two cameras (issue 38); None without a [stereo] table.
    stereo: StereoParams | None = None
    # A 3D rig's backbone beyond the planar rod: torsion and the second bending axis (issue
    # 38); None without a [rod3d] table (core/rod3d.py then takes a round section's).
    rod3d: Rod3DParams | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("sim", "hardware"):
            raise RigError(f"kind must be 'sim' or 'hardware', got {self.kind!r}")
        if self.rod3d is not None and not isinstance(self.rod3d, Rod3DParams):
            raise RigError("rod3d must be a [rod3d] table")
        if self.stereo is not None:
            if not isinstance(self.stereo, StereoParams):
                raise RigError("stereo must be a [stereo] table")
            if self.kind == "hardware" and self.stereo.simulated:
                raise RigError("stereo.sources: a hardware rig's cameras are devices, URLs or "
                               "videos, not \"sim\"")
            if self.kind == "hardware" and not self.stereo.calibration:
                raise RigError("stereo.calibration: a hardware rig's two cameras need their "
                               "calibration file (StereoCalibration.save's JSON)")
        object.__setattr__(self, "muscles", tuple(self.muscles))
        n = len(self.muscles)
        if not 1 <= n <= MAX_MUSCLES:
            raise RigError(f"muscles must list 1 to {MAX_MUSCLES} muscles, got {n}")
        names = [m.name for m in self.muscles]
        if len(set(names)) != n:
            raise RigError(f"muscles need distinct names, got {names}")
        # The board drives one regulator per muscle: fill or check its per-channel tables.
        if self.board.n_channels != n:
            object.__setattr__(self, "board", self.board.for_channels(n))
        L = self.rod.length_m
        for s in self.grid.marker_s_m:
            if not (0.0 <= s <= L):
                raise RigError(f"grid.marker_s_m: marker at {s} m lies outside [0, L = {L}] m")
        for m in self.muscles:
            if m.span_end_m > L + 1e-12:
                raise RigError(f"muscles[{m.name}].span_end_m = {m.span_end_m} exceeds L = {L}")
        for i, top in enumerate(self.max_pressures_pa):
            if self.controller.max_pressure_pa > top:
                m = self.muscles[i]
                which = ("regulator.max_pressure_pa" if top < m.max_pressure_pa
                         else f"muscles[{m.name}].max_pressure_pa")
                raise RigError(
                    f"controller.max_pressure_pa = {self.controller.max_pressure_pa / 1e3:g} kPa "
                    f"exceeds channel {i + 1}'s limit of {top / 1e3:g} kPa ({which}): the QP "
                    "would ask the board for pressures it refuses")

    @property
    def n_muscles(self) -> int:
        """N: muscles = board channels = entries of every pressure vector."""
        return len(self.muscles)

    @property
    def muscle_names(self) -> tuple[str, ...]:
        return tuple(m.name for m in self.muscles)

    @property
    def planar(self) -> bool:
        """Every muscle bends the rod in one plane (phi = +-90 deg): what the planar loop,
        estimator and dashboard run. Otherwise a 3D rig (core/rod3d.py, issue 38)."""
        return all(m.in_plane for m in self.muscles)

    @property
    def muscle_angles_rad(self) -> tuple[float, ...]:
        """phi per muscle (rad), in muscle (= channel) order."""
        return tuple(m.phi_rad for m in self.muscles)

    @property
    def max_pressures_pa(self) -> tuple[float, ...]:
        """The one pressure limit per channel, Pa, in muscle (= channel) order: the muscle's
        own maximum, capped by its regulator's. The QP's bound (with the controller's own
        maximum, which the rig keeps at or below it), the API's ranges, the plants' regulators,
        the statics' searches and the board's refusal rule all read it here."""
        cap = self.regulator.max_pressure_pa
        return tuple(min(m.max_pressure_pa, cap) for m in self.muscles)

    def replace(self, **sections: Any) -> RigParams:
        """A copy with whole sections replaced (``rig.replace(rod=...)``)."""
        return dataclasses.replace(self, **sections)


_SECTIONS: dict[str, type] = {
    "rod": RodParams,
    "grid": GridParams,
    "plant": PlantParams,
    "regulator": RegulatorParams,
    "camera": CameraParams,
    "vision": VisionParams,
    "board": BoardParams,
    "controller": ControllerParams,
}

# Edge units a rig file may use instead of SI: a key with the alias converts to the SI key; a
# rate "per" the unit (``pwm_per_kpa``) converts the other way.
_UNIT_ALIASES = {"_deg": ("_rad", math.pi / 180.0), "_kpa": ("_pa", 1e3)}


def _build(cls: type, owner: str, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise RigError(f"[{owner}] must be a table")
    names = {f.name: f for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        target, convert = key, None
        for alias, (si_token, factor) in _UNIT_ALIASES.items():
            candidate = key.replace(alias, si_token, 1)
            if alias in key and candidate in names:
                per_unit = f"_per{alias}" in key
                target = candidate
                convert = (lambda v, f=factor: v / f) if per_unit else (lambda v, f=factor: v * f)
        if target not in names:
            raise RigError(f"{owner}.{key}: unknown key (known: {', '.join(sorted(names))})")
        if target in kwargs:
            raise RigError(f"{owner}.{key}: given twice (in two units?)")
        if convert is not None:
            items = value if isinstance(value, list) else [value]
            if not all(isinstance(v, int | float) and not isinstance(v, bool) for v in items):
                raise RigError(f"{owner}.{key} must be a number or a list of numbers, "
                               f"got {value!r}")
            converted = [convert(float(v)) for v in items]
            value = tuple(converted) if isinstance(value, list) else converted[0]
        elif isinstance(value, list):
            value = tuple(value)
        kwargs[target] = value
    try:
        return cls(**kwargs)
    except TypeError as exc:  # e.g. a string where a number belongs
        raise RigError(f"[{owner}]: {exc}") from exc


def _side_of(angle: Any, in_rad: bool) -> int:
    """The planar side a muscle's bend leans to (sin phi's sign; +1 on the axis); +1 for an
    angle that is not a number (MuscleParams then says what is wrong with it)."""
    if isinstance(angle, bool) or not isinstance(angle, int | float) or not math.isfinite(angle):
        return 1
    return -1 if math.sin(angle if in_rad else math.radians(angle)) < -1e-12 else 1


def rig_from_dict(raw: dict[str, Any]) -> RigParams:
    """Build and validate a rig from the parsed TOML tables."""
    # [calibration] marks the parameters `softarm calibrate` may fit (core/calibration.py);
    # it is not part of the rig's physics, so it is accepted here and read there.
    known = {"kind", "name", "muscles", "calibration", "stereo", "rod3d", *_SECTIONS}
    for key in raw:
        if key not in known:
            raise RigError(f"{key}: unknown key (known: {', '.join(sorted(known))})")
    kwargs: dict[str, Any] = {}
    for key in ("kind", "name"):
        if key in raw:
            if not isinstance(raw[key], str):
                raise RigError(f"{key} must be a string")
            kwargs[key] = raw[key]
    for key, cls in _SECTIONS.items():
        if key in raw:
            kwargs[key] = _build(cls, key, raw[key])
    # [stereo] (issue 38): optional; None is rig_to_dict's form of a rig without one.
    if raw.get("stereo") is not None:
        kwargs["stereo"] = _build(StereoParams, "stereo", raw["stereo"])
    if raw.get("rod3d") is not None:
        kwargs["rod3d"] = _build(Rod3DParams, "rod3d", raw["rod3d"])
    if "muscles" in raw:
        if not isinstance(raw["muscles"], list):
            raise RigError("muscles must be an array of tables ([[muscles]])")
        muscles = []
        for i, m in enumerate(raw["muscles"]):
            angled = isinstance(m, dict) and ("angle_deg" in m or "angle_rad" in m)
            # A muscle given by its angle around the backbone needs no planar side: the side
            # its bend leans to (sin phi's sign; +1 on the axis) is taken.
            for required in ("name",) if angled else ("name", "side"):
                if not isinstance(m, dict) or required not in m:
                    raise RigError(f"muscles[{i}].{required}: missing required value")
            if angled and "side" not in m:
                m = {**m, "side": _side_of(m.get("angle_rad", m.get("angle_deg")),
                                           "angle_rad" in m)}
            muscles.append(_build(MuscleParams, f"muscles[{i}]", m))
        kwargs["muscles"] = tuple(muscles)
    try:
        return RigParams(**kwargs)
    except TypeError as exc:
        raise RigError(str(exc)) from exc


def read_rig_tables(path: str | Path | None = None) -> dict[str, Any]:
    """The parsed TOML tables of a rig file (default ``rigs/sim.toml``), not yet validated."""
    p = Path(path) if path is not None else DEFAULT_RIG_PATH
    try:
        text = p.read_text()
    except OSError as exc:
        raise RigError(f"cannot read rig file {p}: {exc.strerror or exc}") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{p}: not valid TOML: {exc}") from exc


def load_rig(path: str | Path | None = None, *, planar: bool = True) -> RigParams:
    """Read and validate a TOML rig file (default ``rigs/sim.toml``). ``planar``: refuse a
    rig whose muscles leave the plane (the loop, the estimator and the dashboard are planar;
    core/rod3d.py and core/controller3d.py take 3D rigs: core/muscle_ring.py ``load_rig3d``)."""
    rig = rig_from_dict(read_rig_tables(path))
    if planar and not rig.planar:
        angles = ", ".join(f"{m.name} {math.degrees(m.phi_rad):g} deg" for m in rig.muscles)
        raise RigError(f"{path or DEFAULT_RIG_PATH}: a 3D rig (muscles around the backbone: "
                       f"{angles}); the control loop, the estimator and the dashboard run "
                       "planar rigs only (muscles at +-90 deg) so far (issue 38)")
    return rig


def rig_to_dict(rig: RigParams) -> dict[str, Any]:
    """Plain-data form of a rig (SI field names), e.g. to store with a trial record."""

    def plain(obj: Any) -> Any:
        if dataclasses.is_dataclass(obj):
            return {f.name: plain(getattr(obj, f.name)) for f in fields(obj)}
        if isinstance(obj, tuple | list):
            return [plain(v) for v in obj]
        return obj

    return plain(rig)
