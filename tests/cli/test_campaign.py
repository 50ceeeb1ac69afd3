"""examples/campaign.py against a live sim server: its trials run with the rig's default
controller settings whatever the dashboard left (and the table says which), and a trial that did
not run to its own end is listed with its reason and kept out of the statistics."""

from __future__ import annotations

import importlib.util
import threading
from pathlib import Path

from tests.helpers.server_harness import TOKEN, LiveServer, wait_for

CAMPAIGN = Path(__file__).resolve().parents[2] / "examples" / "campaign.py"


def _campaign():
    spec = importlib.util.spec_from_file_location("campaign", CAMPAIGN)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_campaign_sends_the_rigs_settings_and_excludes_a_stopped_trial(tmp_path, capsys):
    campaign = _campaign()
    with LiveServer(tmp_path, sim_speed=4.0) as srv:
        rig = srv.lab.rig_params.controller
        # What an operator left in the dashboard: the campaign must not inherit it.
        assert srv.http.put("/api/controller", json={"gain_lower_bound": 1e4}).status_code == 200

        def stop_the_second() -> None:
            tid = wait_for(lambda: srv.lab.runner.running_trial_id
                           if (srv.lab.runner.running_trial_id or 0) >= 2 else None,
                           timeout_s=120, what="the second trial running")
            srv.http.post(f"/api/trials/{tid}/stop")
            # A stopped trial pauses the campaign's queue; the operator (not the script)
            # resumes it.
            wait_for(lambda: srv.http.get("/api/queue").json()["state"] == "paused",
                     timeout_s=60, what="the queue paused by the stop")
            assert srv.http.post("/api/queue/resume").status_code == 200

        stopper = threading.Thread(target=stop_the_second, daemon=True)
        stopper.start()
        # stop_error tiny: no trial converges before the stopper sees it (each times out).
        rc = campaign.main(["--url", srv.base, "--token", TOKEN, "--pressures", "10",
                            "--trials", "3", "--timeout", "4", "--rest-window", "0.5",
                            "--times", "0.5", "--controller", '{"stop_error": 0.001}'])
        stopper.join(5)
        trials = srv.http.get("/api/trials").json()
    out = capsys.readouterr().out
    assert rc == 0, out
    assert len(trials) == 3
    # Every trial ran with the rig's gain, not the dashboard's 1e4, and the override.
    assert {t["controller"]["gain_lower_bound"] for t in trials} == {rig.gain_lower_bound}
    assert {t["controller"]["stop_error"] for t in trials} == {0.001}
    stopped = [t for t in trials if t["status"] == "stopped"]
    assert len(stopped) == 1 and stopped[0]["id"] == 2
    assert f"controller: mode {rig.mode}, k_bar {rig.gain_lower_bound:g}" in out, out
    assert "stop 0.001" in out and "timeout 4 s" in out
    assert "excluded from the statistics: 1 trial that did not run to an end (#2 stopped" in out
    row = next(line for line in out.splitlines() if line.startswith("| 10 kPa"))
    # Two trials counted (both timed out), the stopped one named as excluded.
    assert row.startswith("| 10 kPa (1 excluded) | 0/2 |"), row


def test_campaign_help_names_each_default_once(capsys):
    campaign = _campaign()
    try:
        campaign.main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0
    text = capsys.readouterr().out
    assert "(default: None)" not in text
    assert "trials per target (default: 5)" in " ".join(text.split())
