"""Trial frames on disk (app/server/records/frames.py): recorded with a vision trial, bounded,
overlay
reproducible from the index, a torn index line survived."""

from __future__ import annotations

import json

import cv2
import numpy as np

from app.server.records.frames import FrameStore, overlay_jpeg, read_index
from core.devices.base import Frame
from core.estimation import MarkerObservation, StateEstimate
from tests.helpers.server_harness import LiveServer


class _FakeRunner:
    def __init__(self) -> None:
        self.latest_view = None
        self.period_listeners: list = []
        self.trial_end_listeners: list = []


class _FakeRecorder:
    def __init__(self) -> None:
        self.updates: list = []

    def end_trial(self, trial_id, fields):
        self.updates.append((trial_id, fields))


def _estimate(x: float) -> StateEstimate:
    obs = (MarkerObservation(x, 50.0, 0.3, 6.0, 0), MarkerObservation(x + 20, 80.0,
                                                                        float("nan"), 6.0, 1))
    return StateEstimate(True, None, 2, 0.0, None, None, obs)


def _drive(store: FrameStore, runner: _FakeRunner, n: int, trial_id: int = 7) -> None:
    rng = np.random.default_rng(0)
    for k in range(n):
        image = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
        runner.latest_view = (Frame(image, k / 30, k), _estimate(10.0 + k))
        for _ in range(2):  # a second period with the same frame records nothing
            for fn in runner.period_listeners:
                fn({"trial": {"id": trial_id, "elapsed_s": k / 30}})
    for fn in runner.trial_end_listeners:
        fn(trial_id, "converged")


def test_store_every_other_frame_with_its_detections(tmp_path):
    runner, recorder = _FakeRunner(), _FakeRecorder()
    store = FrameStore(tmp_path, every=2, queue_len=64)
    store.attach(runner, recorder)
    store.start()
    _drive(store, runner, 10)
    assert store.flush()
    store.stop()
    frames = read_index(store.directory(7))
    assert [f.n for f in frames] == [0, 1, 2, 3, 4]
    assert [f.t_s for f in frames] == [round(k / 30, 4) for k in (0, 2, 4, 6, 8)]
    assert frames[1].markers[0][:3] == [0, 12.0, 50.0]
    assert np.isnan(frames[1].markers[1][3])  # an unread angle stays unknown
    assert recorder.updates == [(7, {"frames_dir": "frames/trial_7"})]
    jpg = overlay_jpeg(store.directory(7), frames[1])
    img = cv2.imdecode(np.frombuffer(jpg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (120, 160, 3)
    store.delete(7)
    assert not store.directory(7).exists()


def test_store_stops_at_its_bound_and_says_so(tmp_path):
    runner = _FakeRunner()
    store = FrameStore(tmp_path, max_bytes=100_000, queue_len=64)
    store.attach(runner)
    store.start()
    _drive(store, runner, 20)  # noise JPEGs of ~30 kB each
    store.flush()
    store.stop()
    d = store.directory(7)
    frames = read_index(d)
    assert 1 <= len(frames) < 20
    assert sum(p.stat().st_size for p in d.glob("*.jpg")) <= 100_000
    assert "truncated" in (d / "index.jsonl").read_text().splitlines()[-1]


def test_torn_index_line_is_skipped(tmp_path):
    (tmp_path / "index.jsonl").write_text(json.dumps(
        {"n": 0, "t_s": 0.0, "file": "000000.jpg", "found": 0, "valid": False,
         "reason": "x", "markers": []}) + "\n{\"n\": 1, \"t_")
    assert [f.n for f in read_index(tmp_path)] == [0]


def test_vision_trial_records_its_frames(tmp_path):
    # The lock-step in-process sim: its camera renders one frame each period, which the bound
    # below counts on (the twin renders on its own clock: on a busy box the store saw 24 of
    # its frames in 31 periods, 14 written and 10 counted dropped, and this test failed).
    with LiveServer(tmp_path, state_source="vision", sim_speed=2.0, twin=False) as srv:
        tid = srv.start_trial(target={"from_pressure_kpa": [5, 0]}, timeout_s=1.0)
        srv.wait_trial_end(tid)
        srv.lab.frames.flush()
        srv.lab.recorder.flush()
        from sqlmodel import Session

        from app.server.records.db import Trial
        with Session(srv.lab.engine) as s:
            frames_dir = s.get(Trial, tid).frames_dir
        d = srv.lab.frames_path(frames_dir)
        frames = read_index(d)
        n_samples = srv.trial(tid)["samples_count"]
        dropped = srv.lab.frames.dropped
        kept = all((d / f.file).is_file() for f in frames)
        assert srv.http.delete(f"/api/trials/{tid}").status_code == 204
        gone = not d.exists()
    assert kept and gone  # deleted with the trial
    assert d == tmp_path / "frames" / f"trial_{tid}"
    # One frame per period that brought one (the sim camera renders every period), kept or
    # counted as dropped: a writer starved of CPU on a busy box drops frames rather than hold
    # the loop, and says how many (so this asserts that nothing is lost uncounted, not a rate).
    assert 0.8 * n_samples <= len(frames) + dropped and len(frames) <= n_samples + 1
    assert len(frames) >= 1
    assert all(b.t_s > a.t_s for a, b in zip(frames, frames[1:], strict=False))
    assert frames[-1].valid and frames[-1].found == 10
