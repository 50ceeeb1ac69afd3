"""Which controllers this server can run (GET /api/controllers, issue 37): every one the
registry knows (core/controllers/registry.py: the built-ins, then each ``softarm.controllers``
entry point), described for a form: its name, version, one line of its docstring, where it
comes from, and its ``Params`` as fields (type, default, and the bounds where the type says
them).

Bounds are read where they are declared, never guessed from ``__post_init__``'s code: a
pydantic model's constraints (``Field(gt=0)``), a dataclass field's ``Annotated`` constraints
(``Annotated[float, annotated_types.Gt(0)]``, read through pydantic's schema of the dataclass)
or its ``field(metadata={"minimum": 0, "exclusive_minimum": True, "description": ...})``.
A field's description is its schema's or metadata's, else the Params docstring's
``` ``name``: text``` entry. A package whose entry point does not load is listed with its
``error`` (and no parameters), so the operator sees why it cannot be chosen."""

from __future__ import annotations

import dataclasses
import re
import sys
import typing
from importlib import metadata
from typing import Any

from core.controllers import registry
from core.controllers.api import Controller

__all__ = ["catalogue", "describe", "params_fields", "one_line"]

_JSON_TYPES = {float: "number", int: "integer", bool: "boolean", str: "string"}
_SCHEMA_TYPES = ("number", "integer", "boolean", "string")
MAX_DESCRIPTION = 300


def one_line(doc: str | None) -> str:
    """The first sentence of ``doc``'s first paragraph, on one line (at most 300 chars)."""
    if not doc:
        return ""
    para = re.split(r"\n\s*\n", doc.strip(), maxsplit=1)[0]
    text = " ".join(para.split())
    m = re.search(r"(?<=[.!?])\s+(?=[A-Z(`])", text)
    if m:
        text = text[:m.start()]
    return text if len(text) <= MAX_DESCRIPTION else text[:MAX_DESCRIPTION - 1] + "…"


def _class_doc(cls: type) -> str:
    """The class's own docstring (never Controller's, which every subclass would inherit),
    else its module's."""
    own = cls.__dict__.get("__doc__")
    if own:
        return one_line(own)
    module = sys.modules.get(cls.__module__)
    return one_line(getattr(module, "__doc__", None))


def _docstring_entries(doc: str | None) -> dict[str, str]:
    """``name``: text entries of a Params docstring (up to the next ``;`` entry or the end)."""
    if not doc:
        return {}
    text = " ".join(doc.split())
    out: dict[str, str] = {}
    for m in re.finditer(r"``(\w+)``:\s*(.*?)(?=;\s*``\w+``:|$)", text):
        out[m.group(1)] = m.group(2).strip().rstrip(".;")
    return out


def _jsonable(value: Any) -> Any:
    """``value`` if it is plain JSON (a default the form can show), else None."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if value == value and abs(value) != float("inf") else None
    if isinstance(value, (list, tuple)):
        items = [_jsonable(v) for v in value]
        return items if all(i is not None for i in items) else None
    return None


def _bounds(prop: dict[str, Any]) -> dict[str, Any]:
    """A JSON-schema property's (or a field's metadata's) bounds as the API names them."""
    out: dict[str, Any] = {}
    for key, lo_hi in (("minimum", "minimum"), ("maximum", "maximum")):
        if isinstance(prop.get(key), (int, float)) and not isinstance(prop.get(key), bool):
            out[lo_hi] = float(prop[key])
    # JSON Schema 2020-12 (pydantic): exclusiveMinimum is the bound itself.
    for key, lo_hi in (("exclusiveMinimum", "minimum"), ("exclusiveMaximum", "maximum")):
        v = prop.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out[lo_hi] = float(v)
            out[f"exclusive_{lo_hi}"] = True
    # A dataclass's metadata: {"minimum": 0, "exclusive_minimum": True}.
    for key in ("exclusive_minimum", "exclusive_maximum"):
        if prop.get(key) is True and key.split("_")[1] in out:
            out[key] = True
    return out


def _choices(prop: dict[str, Any]) -> list[Any] | None:
    """A ``Literal``'s (or an enum's) values, where the schema lists them."""
    values = prop.get("enum")
    if values is None and "const" in prop:
        values = [prop["const"]]
    if isinstance(values, list) and values and all(_jsonable(v) == v for v in values):
        return values
    return None


def _schema_type(prop: dict[str, Any]) -> str | None:
    choices = _choices(prop)
    if choices is not None:
        kinds = {_JSON_TYPES.get(type(v)) for v in choices}
        return kinds.pop() if len(kinds) == 1 and None not in kinds else "other"
    kind = prop.get("type")
    if kind in _SCHEMA_TYPES:
        return kind
    for alt in prop.get("anyOf", []) or []:
        if alt.get("type") in _SCHEMA_TYPES:
            return alt["type"]
    return None


def _pydantic_schema(params_type: type) -> dict[str, Any] | None:
    """The JSON schema of a pydantic model or a dataclass (pydantic reads both); None when
    it cannot be made (a type pydantic does not know)."""
    try:
        schema = getattr(params_type, "model_json_schema", None)
        if callable(schema):
            return schema()
        from pydantic import TypeAdapter
        return TypeAdapter(params_type).json_schema()
    except Exception:  # noqa: BLE001 - the fields are still listed from the dataclass
        return None


def params_fields(params_type: type) -> list[dict[str, Any]]:
    """``params_type``'s fields as ``{name, type, default, required, choices, minimum,
    maximum, exclusive_minimum, exclusive_maximum, description}`` (the keys that apply), in
    their declared order. ``type``: number, integer, boolean, string, or ``other``;
    ``choices``: a ``Literal``'s values."""
    schema = _pydantic_schema(params_type) or {}
    props: dict[str, Any] = schema.get("properties", {}) or {}
    required = set(schema.get("required", []) or [])
    docs = _docstring_entries(params_type.__dict__.get("__doc__"))
    fields: list[dict[str, Any]] = []
    if dataclasses.is_dataclass(params_type):
        try:
            hints = typing.get_type_hints(params_type, include_extras=True)
        except Exception:  # noqa: BLE001 - annotations that do not resolve: their strings
            hints = {}
        for f in dataclasses.fields(params_type):
            if not f.init:
                continue
            prop = dict(props.get(f.name, {}))
            kind = _schema_type(prop)
            if kind is None:
                hint = hints.get(f.name, f.type)
                if typing.get_origin(hint) is typing.Annotated:
                    hint = typing.get_args(hint)[0]
                if isinstance(hint, str):
                    hint = {"float": float, "int": int, "bool": bool, "str": str}.get(hint)
                kind = _JSON_TYPES.get(hint, "other")  # type: ignore[arg-type]
            entry: dict[str, Any] = {"name": f.name, "type": kind}
            if f.default is not dataclasses.MISSING:
                entry["default"] = _jsonable(f.default)
            elif f.default_factory is not dataclasses.MISSING:
                entry["default"] = _jsonable(f.default_factory())
            else:
                entry["required"] = True
            meta = dict(f.metadata or {})
            if (choices := _choices(prop)) is not None:
                entry["choices"] = choices
            entry.update(_bounds(prop))
            entry.update(_bounds(meta))
            description = prop.get("description") or meta.get("description") or docs.get(f.name)
            if description:
                entry["description"] = one_line(str(description))
            fields.append(entry)
        return fields
    for name, prop in props.items():
        entry = {"name": name, "type": _schema_type(prop) or "other"}
        if "default" in prop:
            entry["default"] = _jsonable(prop["default"])
        elif name in required:
            entry["required"] = True
        if (choices := _choices(prop)) is not None:
            entry["choices"] = choices
        entry.update(_bounds(prop))
        description = prop.get("description") or docs.get(name)
        if description:
            entry["description"] = one_line(str(description))
        fields.append(entry)
    return fields


def describe(name: str, cls: type[Controller], entry_point: metadata.EntryPoint | None
             ) -> dict[str, Any]:
    """One controller as GET /api/controllers lists it."""
    out: dict[str, Any] = {
        "name": name, "version": str(getattr(cls, "version", "")),
        "description": _class_doc(cls),
        "source": "built-in" if entry_point is None else "entry point",
        "params": params_fields(cls.Params),
        # The rigs it controls: 2 planar, 3 muscles around the backbone (issue 38).
        "dimensions": [int(d) for d in getattr(cls, "dimensions", (2,))],
    }
    out.update(_origin(entry_point))
    return out


def _origin(entry_point: metadata.EntryPoint | None) -> dict[str, Any]:
    if entry_point is None:
        return {"entry_point": None, "package": None, "package_version": None}
    dist = getattr(entry_point, "dist", None)
    return {"entry_point": entry_point.value,
            "package": dist.metadata["Name"] if dist is not None else None,
            "package_version": dist.version if dist is not None else None}


def catalogue() -> list[dict[str, Any]]:
    """Every controller the server can run, the built-ins first (registry.available's order);
    a package that does not load is listed with its ``error``."""
    eps = {ep.name: ep for ep in metadata.entry_points(group=registry.GROUP)}
    out = []
    for name in registry.available():
        ep = None if name in registry.BUILTINS else eps.get(name)
        try:
            cls = registry.lookup(name)
        except (TypeError, registry.UnknownController) as exc:
            out.append({"name": name, "version": "", "description": "",
                        "source": "entry point", "params": [], "error": str(exc),
                        **_origin(ep)})
            continue
        out.append(describe(name, cls, ep))
    return out
