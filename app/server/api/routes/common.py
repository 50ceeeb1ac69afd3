"""What every router shares: the documented error responses."""

from __future__ import annotations

from typing import Any

from app.server.api.schemas import ErrorBody

__all__ = ["errors"]

_WHY = {
    401: "no token (or not a Bearer one)",
    403: "a wrong token",
    404: "unknown id or name",
    409: "refused in the loop's or the record's current state",
    422: "bad input: `detail` names each field; `errors` lists them",
    429: "too many camera streams (per client or in all)",
    503: "the control loop is not running, or did not answer in time",
}


def errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    """``responses=`` for these status codes, each with the one error body (ErrorBody)."""
    return {code: {"model": ErrorBody, "description": _WHY[code]} for code in codes}
