"""Schemathesis over every route of /openapi.json against a live sim server: no server error,
and every response (status, content type, headers, body) as the schema says (all of
schemathesis' response checks). A bounded example count per route keeps it a CI test."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings

from tests.helpers.server_harness import AUTH, LiveServer

schemathesis = pytest.importorskip("schemathesis")

MAX_EXAMPLES = 12


def a_422_names_its_field(ctx, response, case):
    """What stands for schemathesis' positive_data_acceptance: a request the schema allows may
    still break a rule no JSON schema states (a frequency too slow for its duration, a
    pressure above this rig's limit for one channel: app/server/api/errors.py
    ``Unprocessable``), and gets the documented 422. That check failed such a 422 whenever
    hypothesis drew one (CI, a periodic trajectory at 0.92 Hz for 0.33 s); this one holds
    every 422 to the error shape the API promises: the wrong field named, with why."""
    if response.status_code != 422:
        return None
    body = response.json()
    errors = body.get("errors") if isinstance(body, dict) else None
    assert isinstance(body, dict) and isinstance(body.get("detail"), str) and body["detail"], \
        f"a 422 without its detail: {body!r}"
    assert errors and all(isinstance(e.get("field"), str) and e["field"]
                          and isinstance(e.get("message"), str) and e["message"]
                          for e in errors), f"a 422 that names no field: {body!r}"
    return None


# The paper's two-muscle arm, and the four-muscle arm (pressure vectors, free parameters and
# the shape query's form differ by rig: /openapi.json states each rig's).
RIGS = {"sim": ({}, [5, 0]), "sim_2section": ({"rig": "rigs/sim_2section.toml"}, [5, 0, 0, 5])}


@pytest.mark.parametrize("rig", list(RIGS))
def test_every_route_answers_as_its_schema_says(tmp_path, rig):
    overrides, target = RIGS[rig]
    with LiveServer(tmp_path, **overrides) as live:
        assert live.http.put("/api/target", json={"from_pressure_kpa": target}).status_code \
            == 200
        schema = schemathesis.openapi.from_url(f"{live.base}/openapi.json")
        ops = [r.ok() for r in schema.get_all_operations()]
        assert len(ops) >= 18, [op.label for op in ops]
        # The camera's MJPEG stream has no end on the vision path (the default): schemathesis
        # would wait on it forever. Its frames, 404 and 429 are tested where it is read
        # (tests/server/test_server_hardening.py, test_loop_process.py).
        streams = [op for op in ops if op.path.endswith("/camera.mjpeg")]
        assert len(streams) == 1, [op.label for op in ops]
        ops = [op for op in ops if op not in streams]
        failures: dict[str, str] = {}
        for op in ops:
            @given(case=op.as_strategy())
            @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
                      suppress_health_check=list(HealthCheck))
            def run(case):
                case.call_and_validate(headers=AUTH,
                                       excluded_checks=[schemathesis.checks.positive_data_acceptance],
                                       additional_checks=[a_422_names_its_field])

            try:
                run()
            except KeyboardInterrupt:
                raise
            except BaseException as exc:  # noqa: BLE001 - schemathesis' FailureGroup; reported below
                failures[op.label] = str(exc)[:3000]
            # A schemathesis e-stop or fault must not turn every later route into a 409.
            if live.lab.runner.state in ("estop", "fault"):
                live.http.post("/api/resume")
        assert not failures, "\n\n".join(f"{k}\n{v}" for k, v in failures.items())
