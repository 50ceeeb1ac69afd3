"""Online model correction (beyond the paper): integral action on the moment balance while the
arm holds (docs/model.md, "Model correction").

At any equilibrium of the real arm its moment balance is zero, so whatever the model's residual
R_model(theta, P) (models.py eq. M1) reads there, at the measured shape and the pressures that
hold it, is the model's error delta (N m per joint): a wrong muscle force, a wrong E, a clamp
off by a few degrees. The correction keeps a low-passed estimate b of delta, updated only while
the arm is still (the residual then has no inertia in it), and the controller uses the corrected
actual input l = -(R_model - b) / (rho J). At a steady state b = R_model, so the corrected l is
zero there and the P-form QP (l* = -k e) has nothing left to balance but the error itself: the
steady offset model error / k_bar of the paper's form goes away. With b = 0 (the switch off)
it is the paper's controller.

Wind-up (issue 34): b is a low-pass of residuals the arm really holds, so it cannot grow without
bound as an integral of e_theta can against a saturated muscle; but a model wrong by a large
part of the arm's authority would be "corrected" into a different arm. ``wound_up`` says when
|b| at some joint exceeds a fraction of the muscles' authority (the largest moment one side's
muscles give at P_max, uncontracted), and the controller then faults instead of driving the
arm on that model (core/controller.py).
"""

from __future__ import annotations

import numpy as np

from core.models import RodModel

__all__ = ["MomentCorrection", "StillArm", "correction_from_config", "authority_n_m",
           "STILL_SMOOTHING_S", "STILL_WINDOW_S", "MIN_TIME_CONSTANT_PERIODS",
           "low_pass_periods", "still_periods"]

# The stillness test's shape low-pass and window, in seconds: 5 and 10 periods at the 30 Hz
# they were chosen at (issue 34). Counted in periods, at the paper's 2 Hz they were 2.5 s and
# 5 s, and the correction barely updated within a 15 s trial (Fig. 6 at 2 Hz on the
# end-clamped rod, 0/3: docs/results.md "Issue 34"). At 30 Hz the periods are the same.
STILL_SMOOTHING_S = 5.0 / 30.0
STILL_WINDOW_S = 10.0 / 30.0


# The estimate's low-pass is at least this many periods. Its 0.15 s is 4.5 periods at 30 Hz
# but 0.3 at the paper's 2 Hz, where it averaged no marker noise and one Fig. 6 trial wound up
# after converging (peak |b| 0.0955 N m with the noise, 0.057 without). Chosen on the tuning
# seeds 0-2 (docs/results/issue34/choose_tau_floor_2hz.py): floors 0 / 2 / 4 periods all 9/9,
# mean time 3.44 / 4.61 / 5.78 s, peak |b| 0.070 / 0.051 / 0.044 N m; 2 takes most of the
# noise out of b for 1.2 s. At 30 Hz it changes nothing.
MIN_TIME_CONSTANT_PERIODS = 2.0


def low_pass_periods(time_constant_s: float, rate_hz: float) -> float:
    """The estimate's low-pass at ``rate_hz``, in periods: its time constant, at least
    MIN_TIME_CONSTANT_PERIODS."""
    return max(time_constant_s * rate_hz, MIN_TIME_CONSTANT_PERIODS)


def still_periods(rate_hz: float) -> tuple[float, int]:
    """(smoothing_periods, window_periods) of the stillness test at ``rate_hz``: the times
    above in periods, at least one period each (a slow loop compares consecutive shapes)."""
    return (max(1.0, STILL_SMOOTHING_S * rate_hz),
            max(1, int(round(STILL_WINDOW_S * rate_hz))))


def authority_n_m(model: RodModel, p_max_eff_pa: np.ndarray) -> float:
    """The muscles' authority, N m: the largest moment one side's muscles give together at
    any joint at their effective P_max, uncontracted (the law's factor a - b). 0.38 N m on
    the paper's arm (one muscle per side at 30 kPa)."""
    b0 = model.actuator_matrix(np.zeros(model.grid.n)) * np.asarray(p_max_eff_pa, float)
    return float(max(np.max(np.sum(np.maximum(b0, 0.0), axis=1)),
                     np.max(np.sum(np.maximum(-b0, 0.0), axis=1))))


def correction_from_config(cls, model, rig, config):
    """The correction ``cls`` (MomentCorrection or its 3D form) that ``config`` (the
    controller's parameters) asks for on ``model``, its times in periods of the loop's rate;
    None where the switch is off (the paper's controller)."""
    if not config.model_correction:
        return None
    rate = config.rate_hz
    smoothing, window = still_periods(rate)
    return cls(model, lag_periods=rig.regulator.time_constant_s * rate,
               time_constant_periods=low_pass_periods(config.correction_time_constant_s, rate),
               still_rad=config.correction_still_rad, smoothing_periods=smoothing,
               window_periods=window)


class StillArm:
    """What both corrections (planar and 3D) learn from: whether the arm holds still, and the
    pressure in the muscles. A shape (n,) or (n, 3) is low-passed (``smoothing_periods``) and
    the arm counts as still when the rms over the joints of the smoothed shape's change over
    ``window_periods`` periods is below ``still_rad``; the commands pass the regulators'
    first-order lag (``lag_periods``) to give ``applied_pa``. Arguments as MomentCorrection's."""

    def __init__(self, n_muscles: int, *, smoothing_periods: float, still_rad: float,
                 lag_periods: float, window_periods: int) -> None:
        self._n = int(n_muscles)
        self._smooth = 1.0 / smoothing_periods
        self._still_rad = still_rad
        self._lag = 1.0 - np.exp(-1.0 / lag_periods)
        self._window = int(window_periods)
        self.reset()

    def reset(self) -> None:
        self.applied_pa = np.zeros(self._n)
        self._shape: np.ndarray | None = None
        self._past: list[np.ndarray] = []

    def observe(self, shape: np.ndarray, commanded_pa: np.ndarray) -> bool:
        """One period's shape and the pressures commanded in the period before; whether the
        arm is still (a full window seen, its smoothed shape moved less than the bound)."""
        shape = np.asarray(shape, float)
        if self._shape is None:
            self._shape = shape.copy()
        else:
            self._shape += self._smooth * (shape - self._shape)
        self.applied_pa += self._lag * (np.asarray(commanded_pa, float) - self.applied_pa)
        self._past.append(self._shape.copy())
        if len(self._past) <= self._window:
            return False
        change = (self._shape - self._past.pop(0)).reshape(len(shape), -1)
        return bool(np.sqrt(np.mean(np.sum(change ** 2, axis=1))) <= self._still_rad)


class MomentCorrection:
    """The model's moment error b (n,), N m, estimated from (shape, applied pressure) pairs.

    Args:
        model: the controller's model (its residual is what is corrected).
        time_constant_periods: the estimate's low-pass, in control periods (15 = 0.5 s at
            30 Hz, the controller's ``correction_time_constant_s``): slow against the loop,
            so it acts as an integrator, and it averages the marker noise. 30 (1 s) took the
            25 %-weak corner 4.6-5.7 s to converge on the chain; 15 takes 3.3-4.1 s with the
            same final error and overshoot (docs/results.md, section 5). Discretised exactly,
            gain 1 - exp(-1 / periods), so a slow loop (2 Hz) gets the same time constant.
        smoothing_periods: the shape's low-pass for the stillness test (``still_periods``
            gives it, and the window, from a time at the loop's rate).
        still_rad: the arm counts as still when the rms change of the smoothed shape over
            ``window_periods`` periods is below this ...
        lag_periods: the regulators' lag in periods: the pressure in the muscles is taken as
            the commands through that first-order lag (the residual is linear in P for a given
            shape, so a command that jitters with the noise averages out).
    """

    def __init__(self, model: RodModel, *, time_constant_periods: float = 15.0,
                 smoothing_periods: float = 5.0, still_rad: float = 0.01,
                 lag_periods: float = 4.5, window_periods: int = 10) -> None:
        self.model = model
        self.bias_n_m = np.zeros(model.grid.n)
        self._gain = 1.0 - np.exp(-1.0 / time_constant_periods)
        self._still = StillArm(model.n_muscles, smoothing_periods=smoothing_periods,
                               still_rad=still_rad, lag_periods=lag_periods,
                               window_periods=window_periods)
        self.updates = 0

    def peak_n_m(self) -> float:
        """The largest |b| over the joints, N m."""
        return float(np.max(np.abs(self.bias_n_m)))

    def wound_up(self, limit_n_m: float) -> bool:
        """Whether the correction exceeds ``limit_n_m`` at some joint (module docstring)."""
        return self.peak_n_m() > limit_n_m

    def reset(self) -> None:
        self.bias_n_m[:] = 0.0
        self._still.reset()
        self.updates = 0

    def update(self, theta: np.ndarray, applied_pa: np.ndarray) -> bool:
        """One period's shape (n,) and the pressures commanded in the period before (N,), Pa;
        returns whether the estimate moved (the arm was still)."""
        theta = np.asarray(theta, float)
        if not self._still.observe(theta, applied_pa):
            return False
        # The residual at the newest (noisy) shape, the one the QP evaluates l at: averaged by
        # the low-pass it then carries the noise's own bias of l (the muscle law is convex),
        # which the correction takes out with the model error.
        residual = self.model.residual(theta, self._still.applied_pa)
        self.bias_n_m += self._gain * (residual - self.bias_n_m)
        self.updates += 1
        return True
