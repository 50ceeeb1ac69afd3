"""examples/convergence.ipynb executed (nbclient) against a live sim server: it runs its trials
through app/client.py and writes the convergence figure."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

from tests.helpers.server_harness import TOKEN, LiveServer

NOTEBOOK = Path(__file__).resolve().parents[2] / "examples" / "convergence.ipynb"


@pytest.mark.slow
def test_convergence_notebook_runs_against_the_server(tmp_path, monkeypatch):
    figure = tmp_path / "fig.png"
    with LiveServer(tmp_path, sim_speed=4.0) as srv:
        for key, value in {"SOFTARM_URL": srv.base, "SOFTARM_TOKEN": TOKEN,
                           "SOFTARM_PRESSURES": "10", "SOFTARM_TRIALS": "2",
                           "SOFTARM_TIMEOUT_S": "3", "SOFTARM_REST_S": "0.3",
                           "SOFTARM_FIGURE": str(figure)}.items():
            monkeypatch.setenv(key, value)
        # A gain left in the dashboard: the notebook sends the rig's own settings.
        assert srv.http.put("/api/controller", json={"gain_lower_bound": 1e4}).status_code == 200
        rig_gain = srv.lab.rig_params.controller.gain_lower_bound
        nb = nbformat.read(NOTEBOOK, as_version=4)
        NotebookClient(nb, timeout=60, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
        trials = srv.http.get("/api/trials").json()
    assert figure.stat().st_size > 10_000
    assert [t["name"] for t in trials] == ["notebook 10 kPa #2", "notebook 10 kPa #1"]
    assert all(t["tags"] == ["notebook", "10kPa"] for t in trials)
    assert {t["controller"]["gain_lower_bound"] for t in trials} == {rig_gain}
    out = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code"
                  for o in c.outputs)
    assert f"wrote {figure}" in out
    assert "controller: {'mode': 'p', 'gain_lower_bound': 100000.0" in out, out
