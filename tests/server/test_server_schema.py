"""Schemathesis over every route of /openapi.json against a live sim server: no server error,
and every response (status, content type, headers, body) as the schema says (all of
schemathesis' response checks). A bounded example count per route keeps it a CI test."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings

from tests.helpers.server_harness import AUTH, LiveServer

schemathesis = pytest.importorskip("schemathesis")

MAX_EXAMPLES = 12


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
                case.call_and_validate(headers=AUTH)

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
