"""The one pressure rule: per-channel limits, the controller's cap, and the one check.

Every pressure vector in the system has one entry per muscle (board channel i drives muscle i),
in Pa inside. ``PressureLimits`` holds the rig's per-channel maxima (``RigParams``' one limit
per channel) and, optionally, the controller's cap (``p_max``); ``effective_pa`` is
min(channel, cap) per channel, and ``check`` is the one range check every edge uses: the board
driver's refusal rule (core/devices/base.py), the API's request bodies (app/server/lab.py, the
service), the CLI's flags. The check refuses (``PressureError``, with the offending entry's
index, value and limit, so that each edge words it in its own terms: a field, a flag, a
channel); it never clamps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PressureLimits", "PressureError"]


class PressureError(ValueError):
    """A pressure vector refused: ``index`` is the entry (0-based; None for a wrong length or
    a value that is not a vector), ``value`` and ``top`` in the unit checked."""

    def __init__(self, message: str, *, index: int | None = None, value: float | None = None,
                 top: float | None = None, n: int | None = None, got: int | None = None
                 ) -> None:
        super().__init__(message)
        self.index, self.value, self.top, self.n, self.got = index, value, top, n, got


@dataclass(frozen=True)
class PressureLimits:
    """The limits of one rig's channels (Pa), and the controller's cap (Pa) if any."""

    channel_max_pa: tuple[float, ...]
    cap_pa: float | None = None

    def __post_init__(self) -> None:
        if not self.channel_max_pa:
            raise ValueError("a rig has at least one channel")
        if any(not (math.isfinite(v) and v > 0) for v in self.channel_max_pa):
            raise ValueError(f"channel maxima must be positive, got {self.channel_max_pa}")

    @classmethod
    def of(cls, max_pressures_pa: Sequence[float], cap_pa: float | None = None
           ) -> PressureLimits:
        return cls(tuple(float(v) for v in max_pressures_pa),
                   None if cap_pa is None else float(cap_pa))

    @property
    def n(self) -> int:
        return len(self.channel_max_pa)

    @property
    def effective_pa(self) -> tuple[float, ...]:
        """Each channel's limit under the controller's cap: min(channel, cap)."""
        if self.cap_pa is None:
            return self.channel_max_pa
        return tuple(min(top, self.cap_pa) for top in self.channel_max_pa)

    def check(self, values: object, *, scale: float = 1.0) -> tuple[float, ...]:
        """``values`` (in Pa × ``scale``: ``scale=1e3`` checks kPa) as one finite entry per
        channel within [0, the channel's maximum], returned in Pa; else PressureError."""
        n = self.n
        try:
            arr = np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise PressureError(f"need {n} pressures (one per channel), got {values!r}",
                                n=n) from exc
        if arr.shape != (n,):
            raise PressureError(f"need {n} pressures (one per channel), got {arr.shape[0]}",
                                n=n, got=int(arr.shape[0]))
        for i, (v, top_pa) in enumerate(zip(arr, self.channel_max_pa, strict=True)):
            top = top_pa / scale
            if not math.isfinite(v):
                raise PressureError(f"entry {i + 1}: {v!r} is not finite", index=i,
                                    value=float(v), top=top)
            if not 0.0 <= v <= top:
                raise PressureError(f"entry {i + 1}: {v:g} outside [0, {top:g}]", index=i,
                                    value=float(v), top=top)
        return tuple(float(v) * scale for v in arr)
