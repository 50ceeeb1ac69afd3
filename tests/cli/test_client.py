"""app/client.py against a live sim server: run and wait, list and filter, samples as one
DataFrame with each trial's record as columns, errors as LabError."""

from __future__ import annotations

import pytest

from app.client import LabClient, LabError
from tests.helpers.server_harness import TOKEN, LiveServer, free_port


def test_run_list_and_samples(tmp_path):
    with LiveServer(tmp_path, sim_speed=4.0) as srv:
        lab = LabClient(srv.base, TOKEN)
        a = lab.run_trial("near", from_pressure_kpa=[6, 0], timeout_s=1.0, tags=["x", "y"],
                          note="a note")
        b = lab.run_trial("far", target={"from_pressure_kpa": [0, 9]},
                          controller={"gain_lower_bound": 5e4}, timeout_s=1.0)
        assert a["status"] != "running" and b["status"] != "running"
        assert [t["id"] for t in lab.trials()] == [b["id"], a["id"]]
        assert [t["id"] for t in lab.trials(name="far")] == [b["id"]]
        assert [t["id"] for t in lab.trials(q="NOTE")] == [a["id"]]
        assert [t["id"] for t in lab.trials(tag="y")] == [a["id"]]
        df = lab.samples([a["id"], b["id"]])
        with pytest.raises(LabError) as err:
            lab.trial(12345)
        assert err.value.status == 404 and "not found" in err.value.message
        with pytest.raises(LabError) as err:
            LabClient(srv.base, "wrong-token-123").start_trial("x", from_pressure_kpa=[1, 0])
        assert err.value.status in (401, 403)
    assert len(df) == a["samples_count"] + b["samples_count"]
    assert set(df["trial_id"]) == {a["id"], b["id"]}
    by = df.groupby("trial_id")
    assert by["name"].first().to_dict() == {a["id"]: "near", b["id"]: "far"}
    assert by["target.pressure_kpa"].first().to_dict() == {a["id"]: [6, 0], b["id"]: [0, 9]}
    assert by["controller.gain_lower_bound"].first()[b["id"]] == 5e4
    assert by["tags"].first().to_dict() == {a["id"]: "x,y", b["id"]: ""}
    assert (by["k"].min() == 1).all()
    assert df["target_theta10_rad"].notna().all() and "theta10_rad" in df
    assert {"rig_name", "rig_config_id", "tags", "command1_kpa", "measured2_kpa"} <= set(df)
    assert (df["rig.name"] == "sim").all() and "rig.grid.n_nodes" in df  # the stored rig
    # The QP's gain per grid node; trial b's lower bound shows in its own rows.
    gains = [f"gain{k}" for k in range(1, 31)]
    assert set(gains) <= set(df) and "gain31" not in df
    assert (df.loc[df["trial_id"] == b["id"], gains].min().min()) >= 5e4


def test_unreachable_server_is_a_lab_error():
    with pytest.raises(LabError) as err:
        LabClient(f"http://127.0.0.1:{free_port()}", TOKEN, timeout_s=2).state()
    assert err.value.status == 0


def test_set_pressure_takes_one_pressure_per_muscle(tmp_path):
    with LiveServer(tmp_path, sim_speed=4.0) as srv:
        lab = LabClient(srv.base, TOKEN)
        assert lab.n_muscles == 2
        assert lab.set_pressure(7, 2) == {"pressure_kpa": [7.0, 2.0]}
        assert list(srv.lab.runner.open_loop_pa) == [7e3, 2e3]
        assert lab.set_pressure([3, 4]) == {"pressure_kpa": [3.0, 4.0]}
        with pytest.raises(LabError) as err:
            lab.set_pressure(1, 2, 3)
        assert err.value.status == 422 and "the rig has 2 muscles" in err.value.message
        lab.rest(0.0)
        assert list(srv.lab.runner.open_loop_pa) == [0.0, 0.0]
