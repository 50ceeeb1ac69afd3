"""Which controllers there are: the built-ins (the paper's P and PD forms, and ``ilc``, the
learning one on the P form: core/controllers/ilc.py; ``horizon``, the receding-horizon QP over
the regulators' lag: core/controllers/horizon.py; ``paper3d`` and ``paper3d_pd``, the paper's
forms in 3D for muscles around the backbone: core/controllers/paper3d.py) and every class a
package declares in the ``softarm.controllers`` entry-point group, e.g. in its pyproject.toml::

    [project.entry-points."softarm.controllers"]
    tip-p = "softarm_tip_p:TipP"

The entry point's name is the controller's name (the class's ``name`` must agree). A trial's
choice travels as ``ControllerChoice`` (name and validated parameters as plain data), so it
pickles whatever the controller holds, and is built where the loop runs (``build``)."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any

from core.controllers.api import (
    Controller,
    ControllerContext,
    ParamsError,
    params_dict,
    validate_params,
)
from core.controllers.horizon import Horizon
from core.controllers.ilc import ILC
from core.controllers.paper import PaperP, PaperPD
from core.controllers.paper3d import Paper3DP, Paper3DPD

__all__ = ["GROUP", "BUILTINS", "UnknownController", "ControllerChoice", "available",
           "lookup", "choose", "build"]

log = logging.getLogger("softarm.controllers")

GROUP = "softarm.controllers"
BUILTINS: dict[str, type[Controller]] = {PaperP.name: PaperP, PaperPD.name: PaperPD,
                                         ILC.name: ILC, Horizon.name: Horizon,
                                         Paper3DP.name: Paper3DP, Paper3DPD.name: Paper3DPD}


class UnknownController(LookupError):
    """No controller of that name (neither built in nor installed)."""


def _entry_points() -> dict[str, metadata.EntryPoint]:
    return {ep.name: ep for ep in metadata.entry_points(group=GROUP)}


def available() -> list[str]:
    """Every controller's name: the built-ins first, then the installed ones, sorted."""
    return list(BUILTINS) + sorted(n for n in _entry_points() if n not in BUILTINS)


def lookup(name: str) -> type[Controller]:
    """The controller class called ``name``; UnknownController (with the known names) else.
    A package's entry point that fails to load or is not a Controller is a TypeError naming
    it."""
    if name in BUILTINS:
        return BUILTINS[name]
    eps = _entry_points()
    if name not in eps:
        raise UnknownController(f"no controller {name!r} (known: {', '.join(available())})")
    try:
        cls = eps[name].load()
    except Exception as exc:  # noqa: BLE001 - a broken plug-in is named, never the server's
        raise TypeError(f"controller {name!r} ({eps[name].value}) failed to load: "
                        f"{type(exc).__name__}: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Controller)):
        raise TypeError(f"controller {name!r} ({eps[name].value}) is not a "
                        "core.controllers.api.Controller subclass")
    if getattr(cls, "name", None) != name:
        raise TypeError(f"controller {name!r}: its class says name = "
                        f"{getattr(cls, 'name', None)!r}")
    return cls


@dataclass(frozen=True)
class ControllerChoice:
    """A validated choice: the name, the parameters as a JSON object, and (for the record)
    the version of the class that validated them."""

    name: str
    params: dict[str, Any] = field(default_factory=dict)
    version: str = ""

    def record(self) -> dict[str, Any]:
        return {"name": self.name, "version": self.version, "params": dict(self.params)}


def choose(name: str, params: dict[str, Any] | None = None) -> ControllerChoice:
    """``name`` and ``params`` checked (UnknownController, ParamsError, TypeError for a broken
    package), as plain data that travels."""
    cls = lookup(name)
    validated = validate_params(cls.Params, params)
    return ControllerChoice(name, params_dict(validated), str(cls.version))


def build(choice: ControllerChoice, context: ControllerContext) -> Controller:
    """The controller object, in the calling process (the loop's)."""
    cls = lookup(choice.name)
    return cls(validate_params(cls.Params, choice.params), context)


__all__ += ["ParamsError"]
