"""Choosing a controller over REST, the client and the queue (issue 37): GET /api/controllers
lists the built-ins and every installed package's entry point (its version, one line of its
docstring, its parameters with type, default and declared bounds; a package that does not load
with its error); a queued trial's unknown controller is a 404 and its refused parameters a 409,
both naming the item's field, and nothing is queued; a named controller's name, version and
parameters are in the record's CSV and MCAP headers and in the diff."""

from __future__ import annotations

import dataclasses
import io
import json
from typing import Annotated, Literal

import annotated_types as at
import pytest
from mcap.reader import make_reader
from pydantic import BaseModel, Field

from app.client import LabClient, LabError, trial_item
from app.server.api.schemas import ControllerInfoPublic
from app.server.services.controllers import one_line, params_fields
from tests.helpers.plugins import install, write_dist
from tests.helpers.server_harness import TOKEN, LiveServer

TIP_P = {"gain_pa_per_rad": 30000.0, "feedforward": True}


@pytest.fixture(scope="module")
def srv(tmp_path_factory):
    """The in-process sim (lock-step at 3x), the example package and a broken one installed."""
    tmp = tmp_path_factory.mktemp("controllers_api")
    with pytest.MonkeyPatch.context() as mp:
        write_dist(tmp / "site", "softarm-test-broken", "0.0.1",
                   {"test-broken": "no_such_module_for_softarm:Nothing"})
        install(mp, tmp / "site")
        with LiveServer(tmp, twin=False) as server:
            yield server


def test_the_catalogue_lists_every_controller_the_server_can_run(srv):
    res = srv.http.get("/api/controllers")
    assert res.status_code == 200, res.text
    listed = [ControllerInfoPublic.model_validate(c) for c in res.json()]
    by_name = {c.name: c for c in listed}
    # The built-ins first, in the registry's order, then the packages.
    assert [c.name for c in listed[:2]] == ["paper-p", "paper-pd"]
    assert {"tip-p", "test-misbehave", "test-broken"} <= set(by_name)
    paper = by_name["paper-pd"]
    assert paper.source == "built-in" and paper.entry_point is None and paper.params == []
    assert paper.description.startswith("The paper's PD form") and "\n" not in paper.description
    tip = by_name["tip-p"]
    assert (tip.source, tip.entry_point, tip.package, tip.version) == (
        "entry point", "softarm_tip_p:TipP", "softarm-tip-p", "0.1.0")
    assert tip.error is None and tip.description.startswith("tip-p: a plain proportional")
    fields = {p.name: p for p in tip.params}
    assert [p.name for p in tip.params] == ["gain_pa_per_rad", "feedforward"]
    assert (fields["gain_pa_per_rad"].type, fields["gain_pa_per_rad"].default) == ("number",
                                                                                   20000.0)
    assert (fields["feedforward"].type, fields["feedforward"].default) == ("boolean", True)
    assert "Pa per rad" in fields["gain_pa_per_rad"].description  # its Params docstring's
    # A package whose entry point does not load is listed with why, never hidden or a 500.
    broken = by_name["test-broken"]
    assert broken.source == "entry point" and broken.package == "softarm-test-broken"
    assert "failed to load" in broken.error and "no_such_module_for_softarm" in broken.error
    # The client says the same.
    assert LabClient(srv.base, TOKEN).controllers() == res.json()


def test_the_catalogue_is_in_the_openapi_with_its_model(srv):
    spec = srv.http.get("/openapi.json").json()
    get = spec["paths"]["/api/controllers"]["get"]
    schema = get["responses"]["200"]["content"]["application/json"]["schema"]
    assert schema["items"]["$ref"].endswith("/ControllerInfoPublic")
    assert {"401", "403"} <= set(get["responses"])
    assert "softarm.controllers" in get["description"]
    params = spec["components"]["schemas"]["ControllerParamPublic"]["properties"]
    assert {"name", "type", "default", "minimum", "maximum"} <= set(params)


def test_declared_bounds_and_defaults_are_listed():
    @dataclasses.dataclass(frozen=True)
    class Params:
        """``gain``: the gain (Pa/rad); ``steps``: how many."""

        gain: Annotated[float, at.Gt(0), at.Le(5e4)] = 1e4
        steps: int = dataclasses.field(default=3, metadata={"minimum": 1, "maximum": 9})
        label: str = "x"
        how: Literal["both", "aim"] = "aim"
        needed: bool = dataclasses.field(default=False, metadata={"description": "a flag"})

    fields = {f["name"]: f for f in params_fields(Params)}
    assert fields["gain"] == {"name": "gain", "type": "number", "default": 1e4, "minimum": 0.0,
                              "exclusive_minimum": True, "maximum": 5e4,
                              "description": "the gain (Pa/rad)"}
    assert (fields["steps"]["minimum"], fields["steps"]["maximum"]) == (1.0, 9.0)
    assert fields["steps"]["type"] == "integer" and "exclusive_minimum" not in fields["steps"]
    assert fields["label"]["type"] == "string" and fields["needed"]["description"] == "a flag"
    assert fields["how"] == {"name": "how", "type": "string", "default": "aim",
                             "choices": ["both", "aim"]}

    class Model(BaseModel):
        rate_hz: float = Field(2.0, ge=0.5, lt=50.0, description="how often")
        horizon: int

    fields = {f["name"]: f for f in params_fields(Model)}
    assert fields["rate_hz"] == {"name": "rate_hz", "type": "number", "default": 2.0,
                                 "minimum": 0.5, "maximum": 50.0, "exclusive_maximum": True,
                                 "description": "how often"}
    assert fields["horizon"] == {"name": "horizon", "type": "integer", "required": True}
    assert one_line("First line\n  goes on. Second sentence.\n\nMore.") == "First line goes on."


def test_the_queue_takes_a_named_controller_and_refuses_a_bad_one(srv):
    lab = LabClient(srv.base, TOKEN)
    before = lab.queue.state()["total"]
    target = {"from_pressure_kpa": [12.0, 0.0]}
    good = trial_item("queued tip-p", target=target, timeout_s=2.0,
                      controller={"name": "tip-p", "params": {"gain_pa_per_rad": 25000.0}})
    unknown = trial_item("no such", target=target, controller={"name": "no-such-ctl"})
    bad = trial_item("bad gain", target=target,
                     controller={"name": "tip-p", "params": {"gain_pa_per_rad": -1.0}})
    with pytest.raises(LabError) as exc:
        lab.queue.add([good, unknown])
    assert exc.value.status == 404 and "items[1].trial.controller.name" in str(exc.value)
    assert "no-such-ctl" in str(exc.value) and "tip-p" in str(exc.value)  # the known ones
    with pytest.raises(LabError) as exc:
        lab.queue.add([bad])
    assert exc.value.status == 409, exc.value
    assert "items[0].trial.controller.params" in str(exc.value)
    assert "gain_pa_per_rad: must be > 0" in str(exc.value)  # __post_init__'s words
    assert lab.queue.state()["total"] == before  # nothing was queued
    q = lab.queue.add([good])
    spec = q["items"][-1]["spec"]
    assert spec["controller"] == {"name": "tip-p", "params": {"gain_pa_per_rad": 25000.0}}
    lab.queue.start()
    done = lab.queue.wait(timeout_s=120.0)
    item = next(it for it in done["items"] if it["id"] == q["items"][-1]["id"])
    assert item["status"] == "done" and item["trial_id"] is not None, item
    ctl = lab.trial(item["trial_id"])["controller"]
    assert (ctl["name"], ctl["version"]) == ("tip-p", "0.1.0")
    assert ctl["params"] == {"gain_pa_per_rad": 25000.0, "feedforward": True}


def test_the_record_headers_and_the_diff_name_the_controller(srv):
    tid = srv.start_trial(target={"from_pressure_kpa": [12.0, 0.0]}, timeout_s=1.0,
                          controller={"name": "tip-p", "params": TIP_P})
    srv.wait_trial_end(tid, 60.0)
    base = srv.start_trial(target={"from_pressure_kpa": [12.0, 0.0]}, timeout_s=1.0)
    srv.wait_trial_end(base, 60.0)
    csv = srv.http.get(f"/api/trials/{tid}/samples", params={"format": "csv"}).text
    line = next(x for x in csv.splitlines() if x.startswith("# controller: "))
    ctl = json.loads(line.removeprefix("# controller: "))
    assert (ctl["name"], ctl["version"], ctl["params"]) == ("tip-p", "0.1.0", TIP_P)
    mcap = srv.http.get(f"/api/trials/{tid}/export.mcap")
    assert mcap.status_code == 200
    meta = next(m for m in make_reader(io.BytesIO(mcap.content)).iter_metadata()
                if m.name == "trial")
    assert json.loads(meta.metadata["controller"])["params"] == TIP_P
    diff = srv.http.get("/api/trials/diff", params={"a": tid, "b": base}).json()
    rows = {r["key"]: r for r in diff["controller"]}
    assert rows["name"]["a"] == "tip-p" and rows["name"]["b"] is None and not rows["name"]["same"]
    assert rows["version"]["a"] == "0.1.0"
    assert rows["params.gain_pa_per_rad"]["a"] == 30000.0


def test_put_controller_schema_takes_model_correction():
    """PUT /api/controller's body: ``model_correction`` is a strict boolean, passed through to
    ControllerParams like every other field (app/server/lab.py merged_controller)."""
    from pydantic import ValidationError

    from app.server.api.schemas import ControllerSpec

    spec = ControllerSpec(model_correction=True)
    assert spec.model_dump(exclude_none=True) == {"model_correction": True}
    with pytest.raises(ValidationError, match="model_correction"):
        ControllerSpec(model_correction="yes")
    with pytest.raises(ValidationError, match="model_correction"):
        ControllerSpec(model_correction=1)
