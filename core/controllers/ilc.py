"""Tracking that learns (issue 37): iterative learning control on top of the paper's P form.

For a periodic target the error repeats cycle after cycle (the lag the lead does not remove,
and the static mismatch between the arm and the controller's model, which the feedforward and
the P form leave as an offset). ``ilc`` remembers it: the error of cycle k at the markers,
shifted by the regulators' lag and low-passed over the cycle, moves cycle k+1's aim and
feedforward, on top of the paper's controller as the tracking trial runs it (core/controllers/
paper.py ``_Paper.track``: the QP toward the target the lag ahead, the model's static pressures
as feedforward; core/controller.py QPController itself, not a copy).

The learning law, per phase bin j of the cycle and per marker (docs/model.md, "Tracking that
learns", derives its limit and its stability condition):

    c_{k+1} = Q [ c_k + gain * S e_k ]

- e_k(j): the mean error theta - theta*(t) at the markers of the samples in bin j of cycle k
  (each sample split between its two neighbouring bins by linear weights); samples before
  ``warmup_s`` (the start-up from rest, not periodic) are not learned from;
- S: the shift by ``shift_s`` (default the regulators' time constant): the correction used at
  phase j is the error at phase j + shift, since a command shows in the shape that much later;
  applied as exact phase factors exp(+i w shift) per harmonic;
- Q: a zero-phase low-pass over the cycle, |H|^2 of a second-order Butterworth at
  ``cutoff_hz``: Q(f) = 1 / (1 + (f / cutoff)^4) per harmonic f = h / cycle_s.

At time t the QP aims at theta*(t + lead) - c(t) (c at the markers, interpolated onto the
grid with 0 at the clamp) and its feedforward is the model's inverse statics of that aim
(core/inverse_statics.py: the target's feedforward plus IS(aim) - IS(theta*)); ``correct``
"aim" or "feedforward" applies the correction to one of them alone (for isolating causes).

Fallback: after each cycle its RMS ||e_theta|| is kept; when it grew by more than
``grow_ratio`` over the cycle before on ``grow_cycles`` cycles in a row, or to more than
``worse_ratio`` times the best cycle's (a slow drift), and is above ``floor`` (the noise's
level), the correction is dropped and the paper's controller runs
alone for the rest of the trial, with the reason in every later record and in end_summary.

``end_of_trial`` returns the cycle RMS, the fallback and ``learned`` (the correction table,
bins x markers, rad, rounded to 1e-5): passed back as the ``learned`` parameter (its JSON
text) it seeds the next trial of the same trajectory from its first period."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from core.controllers.api import ControllerContext, ControllerInput, ControllerOutput
from core.controllers.paper import _Paper
from core.estimation import grid_from_markers
from core.inverse_statics import InverseStatics
from core.statics import StaticsSolver

__all__ = ["ILC", "ILCParams", "CycleLearner", "LEARNED_KIND"]

LEARNED_KIND = "softarm-ilc"
_CORRECT = ("both", "aim", "feedforward")
_PROJECT = ("model+path", "model", "none")


class CycleLearner:
    """The learning law over one cycle (module doc), free of any controller: ``at(t)`` the
    correction (m,) at t, ``observe(t, e)`` one sample's error, ``update()`` at a cycle's end.
    ``bins`` phase bins over ``cycle_s``, ``width`` values per bin (the markers)."""

    def __init__(self, cycle_s: float, bins: int, width: int, gain: float, cutoff_hz: float,
                 shift_s: float, warmup_s: float = 0.0) -> None:
        if not (math.isfinite(cycle_s) and cycle_s > 0):
            raise ValueError(f"cycle_s must be positive, got {cycle_s!r}")
        if bins < 2:
            raise ValueError(f"bins must be at least 2, got {bins!r}")
        self.cycle_s = float(cycle_s)
        self.bins = int(bins)
        self.width = int(width)
        self.gain = float(gain)
        self.cutoff_hz = float(cutoff_hz)
        self.shift_s = float(shift_s)
        self.warmup_s = float(warmup_s)
        self.correction = np.zeros((self.bins, self.width))
        f = np.arange(self.bins // 2 + 1) / self.cycle_s
        self.q = (1.0 / (1.0 + (f / self.cutoff_hz) ** 4) if self.cutoff_hz > 0
                  else np.ones_like(f))
        self.s = np.exp(2j * np.pi * f * self.shift_s)
        self._clear()

    def _clear(self) -> None:
        self._sum = np.zeros((self.bins, self.width))
        self._weight = np.zeros(self.bins)

    def _where(self, t_s: float) -> tuple[int, int, float]:
        x = (float(t_s) % self.cycle_s) / self.cycle_s * self.bins
        near = round(x)
        if abs(x - near) < 1e-6:  # on a bin (t a multiple of the bin's width): that bin alone
            return near % self.bins, (near + 1) % self.bins, 0.0
        j = int(math.floor(x))
        return j % self.bins, (j + 1) % self.bins, x - j

    def at(self, t_s: float) -> np.ndarray:
        j0, j1, w = self._where(t_s)
        if w == 0.0:
            return self.correction[j0].copy()
        return (1.0 - w) * self.correction[j0] + w * self.correction[j1]

    def observe(self, t_s: float, error: np.ndarray) -> None:
        if t_s < self.warmup_s - 1e-9:
            return
        e = np.asarray(error, dtype=float)
        if not np.all(np.isfinite(e)):
            return
        j0, j1, w = self._where(t_s)
        self._sum[j0] += (1.0 - w) * e
        self._weight[j0] += 1.0 - w
        if w > 0.0:
            self._sum[j1] += w * e
            self._weight[j1] += w

    def cycle_error(self) -> np.ndarray:
        """The observed cycle's mean error per bin (0 where nothing was observed)."""
        out = np.zeros_like(self._sum)
        seen = self._weight > 0
        out[seen] = self._sum[seen] / self._weight[seen, None]
        return out

    def update(self) -> None:
        """c <- Q (c + gain S e) with the observed cycle's e; then start a new cycle."""
        e = np.fft.rfft(self.cycle_error(), axis=0)
        c = np.fft.rfft(self.correction, axis=0)
        c = self.q[:, None] * (c + self.gain * self.s[:, None] * e)
        self.correction = np.fft.irfft(c, n=self.bins, axis=0)
        self._clear()

    def forget(self) -> None:
        self.correction[:] = 0.0
        self._clear()


def _parse_learned(text: str) -> dict[str, Any] | None:
    if not text:
        return None
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"learned: not JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("kind") != LEARNED_KIND:
        raise ValueError(f"learned: needs an object with kind {LEARNED_KIND!r} (what a trial's "
                         "end_summary['learned'] holds)")
    table = np.asarray(data.get("correction_rad"), dtype=float)
    if table.ndim != 2 or table.shape[0] < 2 or not np.all(np.isfinite(table)):
        raise ValueError("learned: correction_rad must be a finite table, bins x markers")
    cycle = data.get("cycle_s")
    if not (isinstance(cycle, (int, float)) and math.isfinite(cycle) and cycle > 0):
        raise ValueError(f"learned: cycle_s must be a positive number, got {cycle!r}")
    return {"cycle_s": float(cycle), "correction_rad": table}


@dataclass(frozen=True)
class ILCParams:
    """``gain``: the learning gain (0 < gain; stable below 2 cos(phi) / |G| per harmonic,
    docs/model.md); ``cutoff_hz``: Q's cutoff; ``shift_s``: the shift (< 0: the regulators'
    time constant); ``bins``: phase bins per cycle (at most one per period); ``warmup_s``: not
    learned from before this; ``correct``: both | aim | feedforward; ``project``: the span the
    error is projected on (model: the model's response to each muscle; model+path: and the
    direction the target moves in; none); the fallback's ``grow_ratio``, ``grow_cycles``,
    ``worse_ratio`` and ``floor`` (rad); ``learned``: a previous trial's
    end_summary['learned'] as JSON text, to start from."""

    gain: float = 1.0
    cutoff_hz: float = 1.0
    shift_s: float = -1.0
    bins: int = 40
    warmup_s: float = 2.0
    correct: Literal["both", "aim", "feedforward"] = "both"
    grow_ratio: float = 1.1
    grow_cycles: int = 2
    worse_ratio: float = 1.5
    floor: float = 0.04
    project: Literal["model", "model+path", "none"] = "model"
    learned: str = ""

    def __post_init__(self) -> None:
        if not self.gain > 0:
            raise ValueError(f"gain: must be > 0, got {self.gain!r}")
        if not self.cutoff_hz > 0:
            raise ValueError(f"cutoff_hz: must be > 0 Hz, got {self.cutoff_hz!r}")
        if not 2 <= self.bins <= 1000:
            raise ValueError(f"bins: must be in [2, 1000], got {self.bins!r}")
        if not self.warmup_s >= 0:
            raise ValueError(f"warmup_s: must be >= 0 s, got {self.warmup_s!r}")
        if self.project not in _PROJECT:
            raise ValueError(f"project: one of {', '.join(_PROJECT)}, got {self.project!r}")
        if self.correct not in _CORRECT:
            raise ValueError(f"correct: one of {', '.join(_CORRECT)}, got {self.correct!r}")
        if not self.grow_ratio >= 1:
            raise ValueError(f"grow_ratio: must be >= 1, got {self.grow_ratio!r}")
        if not self.grow_cycles >= 1:
            raise ValueError(f"grow_cycles: must be >= 1, got {self.grow_cycles!r}")
        if not self.worse_ratio >= 1:
            raise ValueError(f"worse_ratio: must be >= 1, got {self.worse_ratio!r}")
        if not self.floor >= 0:
            raise ValueError(f"floor: must be >= 0 rad, got {self.floor!r}")
        _parse_learned(self.learned)


class ILC(_Paper):
    """Iterative learning on the paper's P form (the module's doc)."""

    name = "ilc"
    version = "1"
    mode = "p"
    Params = ILCParams

    def __init__(self, params: ILCParams, context: ControllerContext) -> None:
        self.mode = context.config.mode  # the paper's form the rig runs (P by default)
        super().__init__(params, context)
        self.statics = InverseStatics(context.rig)
        self.forward = StaticsSolver(context.rig, slack_muscles=True)
        self._projectors: dict[int, np.ndarray] = {}
        tau = context.rig.regulator.time_constant_s
        self.shift_s = tau if params.shift_s < 0 else float(params.shift_s)
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.learner: CycleLearner | None = None
        self.cycle = 0
        self.cycle_rms: list[float] = []
        self._sq = 0.0
        self._count = 0
        self.learning = True
        self.fallback: str | None = None
        self.seed = "none"
        self.note: str | None = None

    # -- the cycle's bookkeeping -------------------------------------------------------------
    def _setup(self, inp: ControllerInput) -> None:
        cycle_s = float(inp.trajectory.cycle_s)
        bins = self._bins(cycle_s)
        width = len(inp.target.theta_markers_rad)
        self.learner = CycleLearner(cycle_s, bins, width, self.params.gain,
                                    self.params.cutoff_hz, self.shift_s, self.params.warmup_s)
        seed = _parse_learned(self.params.learned)
        if seed is None:
            return
        table = seed["correction_rad"]
        if abs(seed["cycle_s"] - cycle_s) > 1e-6 * cycle_s:
            self.seed = (f"refused: learned for a {seed['cycle_s']:g} s cycle, this trajectory's "
                         f"is {cycle_s:g} s")
        elif table.shape[1] != width:
            self.seed = f"refused: learned at {table.shape[1]} markers, this rig has {width}"
        else:
            if table.shape[0] != bins:  # resampled over the phase (periodic)
                x = np.arange(bins) / bins
                xs = np.arange(table.shape[0]) / table.shape[0]
                table = np.stack([np.interp(x, xs, table[:, i], period=1.0)
                                  for i in range(width)], axis=1)
            self.learner.correction = table.copy()
            self.seed = "used"

    def _end_cycle(self) -> None:
        """The cycle just ended: its RMS, the fallback rule, the learning update."""
        if self._count:
            self.cycle_rms.append(math.sqrt(self._sq / self._count))
        self._sq, self._count = 0.0, 0
        if self.learning and self.learner is not None:
            reason = self._diverged()
            if reason is not None:
                self.learning = False
                self.fallback = reason
                self.learner.forget()
            else:
                self.learner.update()

    def _diverged(self) -> str | None:
        p = self.params
        r = self.cycle_rms
        if len(r) < p.grow_cycles + 1:
            return None
        run = r[-(p.grow_cycles + 1):]
        then = (f"the learning is dropped and the paper's controller runs alone from cycle "
                f"{len(r)}")
        grew = all(b > p.grow_ratio * a for a, b in zip(run[:-1], run[1:], strict=True))
        if run[-1] > p.floor and grew:
            first = len(r) - len(run)
            steps = " -> ".join(f"{v:.3f}" for v in run)
            return (f"the error grew cycle over cycle (RMS of cycles {first}..{len(r) - 1}: "
                    f"{steps}, each more than {p.grow_ratio:g} x the one before): {then}")
        best = min(r[1:-1])  # cycle 0 has the start from rest
        if r[-1] > p.floor and r[-1] > p.worse_ratio * best:
            return (f"the error grew cycle over cycle to {r[-1]:.3f} in cycle {len(r) - 1}, "
                    f"more than {p.worse_ratio:g} x its best cycle's {best:.3f}: {then}")
        return None

    # -- the period --------------------------------------------------------------------------
    def compute(self, inp: ControllerInput) -> ControllerOutput:
        traj = inp.trajectory
        if traj is None or traj.cycle_s is None or traj.kind != "periodic":
            self.note = "no periodic target: the paper's controller alone"
            out = super().compute(inp)
            return ControllerOutput(out.pressures_pa, {**out.record, "learning": False,
                                                       "note": self.note}, out.fault)
        if self.learner is None:
            self._setup(inp)
        t = float(inp.t_s)
        cycle = int(math.floor(t / self.learner.cycle_s + 1e-9))
        while cycle > self.cycle:
            self._end_cycle()
            self.cycle += 1
        if np.isfinite(inp.error_norm):
            self._sq += inp.error_norm ** 2
            self._count += 1
        aim_offset = ff_offset = None
        correction_rms = 0.0
        if self.learning:
            e = np.asarray(inp.estimate.theta_markers_rad, float) - inp.target.theta_markers_rad
            e = (e + np.pi) % (2 * np.pi) - np.pi
            if self.params.project != "none":
                e = self._projector(inp) @ e
            self.learner.observe(t, e)
            c = self.learner.at(t)
            correction_rms = float(np.sqrt(np.mean(c * c)))
            if np.any(c != 0.0):
                aim_offset, ff_offset = self._offsets(inp, c)
        record = {"cycle": self.cycle, "cycle_rms": [round(v, 5) for v in self.cycle_rms],
                  "learning": self.learning, "correction_rms_rad": round(correction_rms, 6),
                  "fallback": self.fallback, "seed": self.seed}
        return self.track(inp, aim_offset, ff_offset, record)

    def _bins(self, cycle_s: float) -> int:
        per_cycle = int(math.floor(cycle_s / self.context.period_s + 1e-9))
        return max(2, min(self.params.bins, per_cycle))

    def prepare_trajectory(self, trajectory: Any) -> None:
        """Before a tracking trial's first period, off the loop's clock: every phase bin's
        projector (N + 1 statics solves a bin), which the first cycle would otherwise pay for
        inside its periods (up to 7 ms a call, 35 ms on a loaded box)."""
        if (trajectory is None or trajectory.cycle_s is None or trajectory.kind != "periodic"
                or self.params.project == "none"):
            return
        cycle_s = float(trajectory.cycle_s)
        bins = self._bins(cycle_s)
        width = len(trajectory.at(0.0).theta_markers_rad)
        for j in range(bins):
            self._projector_at(j, trajectory, cycle_s, bins, width)

    def _projector(self, inp: ControllerInput) -> np.ndarray:
        learner = self.learner
        j = int(round((inp.t_s % learner.cycle_s) / learner.cycle_s * learner.bins)) \
            % learner.bins
        return self._projector_at(j, inp.trajectory, learner.cycle_s, learner.bins,
                                  learner.width)

    def _projector_at(self, j: int, trajectory: Any, cycle_s: float, bins: int,
                      m: int) -> np.ndarray:
        """The projector (m, m) onto the marker shapes the muscles can make near the target
        at bin j: the span of the model's static response to each muscle's pressure, from the
        target's feedforward pressures (one SVD direction per muscle, those above a tenth of
        the largest). Errors outside it no pressure removes; learning them would only drift.
        Cached per phase bin (``prepare_trajectory`` fills the cache before the trial)."""
        key = (j, bins, round(cycle_s, 9))
        proj = self._projectors.get(key)
        if proj is not None:
            return proj
        t0 = j * cycle_s / bins
        sample = trajectory.at(t0)
        if sample.pressures_pa is None:
            proj = np.eye(m)
        else:
            p = np.asarray(sample.pressures_pa, float)
            dead = self.statics.dead_zone_pa
            top = self.statics.p_max_eff_pa + dead
            base = np.maximum(p, dead)
            ref = self.forward.solve(tuple(base)).theta_markers_rad
            cols = []
            for i in range(len(p)):
                step = np.zeros_like(p)
                step[i] = 1e3 if base[i] + 1e3 <= top[i] else -1e3
                shape = self.forward.solve(tuple(base + step)).theta_markers_rad
                cols.append((shape - ref) / step[i])
            basis = self._unit(np.array(cols).T)
            if self.params.project == "model+path":
                # The direction the target itself moves in at this phase: its shapes are the
                # arm's own (a trajectory between postures it holds), so the arm can make it
                # even where the model's response points elsewhere (the mismatched rod).
                h = cycle_s / bins
                here = sample.theta_markers_rad
                ahead = trajectory.at(t0 + h).theta_markers_rad - here
                behind = here - trajectory.at(max(t0 - h, 0.0)).theta_markers_rad
                step = ahead if np.linalg.norm(ahead) >= np.linalg.norm(behind) else behind
                basis = np.column_stack([basis, self._unit(step[:, None])])
            u, sv, _ = np.linalg.svd(basis, full_matrices=False)
            keep = u[:, sv > 0.1 * sv.max()] if sv.max() > 0 else np.zeros((m, 0))
            proj = keep @ keep.T
        self._projectors[key] = proj
        return proj

    @staticmethod
    def _unit(cols: np.ndarray) -> np.ndarray:
        """The span's leading directions (SVD, above a tenth of the largest), orthonormal."""
        if not np.any(cols):
            return np.zeros((cols.shape[0], 0))
        u, sv, _ = np.linalg.svd(cols, full_matrices=False)
        return u[:, sv > 0.1 * sv.max()]

    def _offsets(self, inp: ControllerInput, c: np.ndarray
                 ) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The aim's move on the grid (-c interpolated, 0 at the clamp) and the feedforward's
        (the model's inverse statics of the moved aim less of the aim)."""
        grid = self.qp.model.grid
        offset = grid_from_markers(grid, -c) - grid_from_markers(grid, np.zeros_like(c))
        ff = None
        if self.params.correct in ("both", "feedforward") and self.aim.feedforward_weight > 0:
            lead = self.aim.lead_s
            aim = inp.trajectory.at(inp.t_s + lead).theta_grid_rad
            ff = self.statics.pressures(aim + offset) - self.statics.pressures(aim)
        return (offset if self.params.correct in ("both", "aim") else None), ff

    def end_of_trial(self, outcome: Any) -> dict[str, Any]:
        if self.learner is not None and self._count * self.context.period_s >= (
                0.5 * self.learner.cycle_s - 1e-9):  # the last cycle, ended by the trial
            self.cycle_rms.append(math.sqrt(self._sq / self._count))
            self._sq, self._count = 0.0, 0
        learned = None
        if self.learner is not None and self.fallback is None:
            learned = {"kind": LEARNED_KIND, "version": 1, "cycle_s": self.learner.cycle_s,
                       "bins": self.learner.bins, "markers": self.learner.width,
                       "shift_s": self.learner.shift_s,
                       "correction_rad": np.round(self.learner.correction, 5).tolist()}
        return {"cycles": len(self.cycle_rms), "cycle_rms": [round(v, 5) for v in self.cycle_rms],
                "fallback": self.fallback, "seed": self.seed, "note": self.note,
                "learned": learned}
