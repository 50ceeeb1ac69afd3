"""The viser scene (app/server/viz.py) for N muscles: each muscle a line along its own span, on
its own side, in its own colour (the dashboard's), pale vented and full at its maximum pressure."""

from __future__ import annotations

import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.server.viz import (
    CLAMP_HEIGHT_M,
    MUSCLE_COLOURS,
    TARGET_COLOUR,
    SceneView,
    muscle_colour,
    muscle_polyline,
    viser_rgb,
)
from core.kinematics import centreline, make_grid
from core.params import load_rig

ROOT = Path(__file__).resolve().parents[2]


def _rgb(hex_: str) -> tuple[int, int, int]:
    return tuple(int(hex_[k:k + 2], 16) for k in (1, 3, 5))


def test_the_3d_view_and_the_dashboard_share_the_muscle_colours():
    js = (ROOT / "static" / "js" / "muscles.js").read_text()
    listed = re.search(r"export const MUSCLE_COLOURS = \[([^\]]*)\]", js)
    assert listed, "static/js/muscles.js lists MUSCLE_COLOURS"
    assert tuple(re.findall(r'"(#[0-9a-fA-F]{6})"', listed.group(1))) == MUSCLE_COLOURS
    assert len(set(MUSCLE_COLOURS)) == len(MUSCLE_COLOURS) == 8  # MAX_MUSCLES
    # The target is drawn in one colour everywhere, and it is no muscle's.
    target = re.search(r'export const TARGET_COLOUR = "(#[0-9a-fA-F]{6})"', js)
    assert target and target.group(1) == TARGET_COLOUR
    assert TARGET_COLOUR not in MUSCLE_COLOURS
    charts = (ROOT / "static" / "js" / "charts.js").read_text()
    assert f'target: "{TARGET_COLOUR}"' in charts


def test_muscle_colour_runs_from_a_pale_tint_to_the_full_colour():
    for i, hex_ in enumerate(MUSCLE_COLOURS):
        assert muscle_colour(i, 1.0) == _rgb(hex_)
        assert muscle_colour(i, 5.0) == _rgb(hex_)  # clipped
        vented = np.array(muscle_colour(i, 0.0), float)
        grey = np.array([185.0, 185.0, 185.0])
        # Vented: 35 % of its colour on grey, so it is still told from the others.
        np.testing.assert_allclose(vented, 0.35 * np.array(_rgb(hex_)) + 0.65 * grey, atol=0.5)
    assert muscle_colour(0, float("nan")) == muscle_colour(0, 0.0)
    assert len({muscle_colour(i, 0.0) for i in range(8)}) == 8


def test_colours_for_viser_are_linearised_srgb():
    """viser shows its 0-255 values as linear light: sRGB mid-grey 188 is linear 0.5."""
    assert viser_rgb((0, 255, 188)) == (0, 255, 128)
    assert viser_rgb((10, 10, 10)) == (1, 1, 1)  # the linear toe below 0.04045


def test_a_muscle_on_the_straight_rod_lies_on_its_span_at_its_offset():
    rod = np.column_stack([np.zeros(31), np.linspace(0.0, 0.3, 31)])
    line = muscle_polyline(rod, 0.3, 0.15, 0.3, -0.018, 15)
    assert line.shape == (16, 2)
    np.testing.assert_allclose(line[:, 0], -0.018)
    np.testing.assert_allclose(line[:, 1], np.linspace(0.15, 0.3, 16))


def test_a_muscle_on_an_arc_is_the_concentric_arc_offset_by_its_side():
    """Constant curvature κ: the centreline is a circle of radius 1/κ about (1/κ, 0) (θ grows
    toward +y); a muscle at side·offset lies on the circle of radius 1/κ - side·offset."""
    kappa, length = 4.0, 0.3
    s = np.linspace(0.0, length, 301)
    rod = np.column_stack([(1 - np.cos(kappa * s)) / kappa, np.sin(kappa * s) / kappa])
    centre = np.array([1 / kappa, 0.0])
    for side_offset in (0.018, -0.018):
        line = muscle_polyline(rod, length, 0.1, 0.25, side_offset, 40)
        radius = np.linalg.norm(line - centre, axis=1)
        np.testing.assert_allclose(radius, 1 / kappa - side_offset, atol=1e-6)
        # It starts and ends at its span's ends (measured along the centreline).
        angle = np.arctan2(line[:, 1], centre[0] - line[:, 0])
        np.testing.assert_allclose(angle[[0, -1]], kappa * np.array([0.1, 0.25]), atol=1e-6)


def _lab(rig_path: Path) -> SimpleNamespace:
    rig = load_rig(rig_path)
    return SimpleNamespace(rig_params=rig, rig=SimpleNamespace(grid=make_grid(rig)),
                           hub=SimpleNamespace(latest=None),
                           replay_path=lambda tid: Path("/nonexistent") / f"trial_{tid}.viser")


@pytest.fixture()
def scene(request):
    view = SceneView(_lab(ROOT / "rigs" / request.param), port=0)
    yield view
    view.server.stop()


def _world_z_range(handle) -> tuple[float, float]:
    z = np.asarray(handle.points)[:, :, 2]
    return float(z.min()), float(z.max())


@pytest.mark.parametrize("scene", ["sim_2section.toml"], indirect=True)
def test_four_muscles_each_on_its_own_span_side_and_pressure(scene):
    rig = scene.lab.rig_params
    assert len(scene.muscles) == rig.n_muscles == 4
    grid = scene.lab.rig.grid
    theta = np.linspace(0.0, 0.6, grid.n)  # bent toward +y
    rod = centreline(grid, theta)
    scene.update({"points_m": rod.tolist(), "command_kpa": [30.0, 0.0, 15.0, 0.0],
                  "theta_markers_rad": None, "target_markers_rad": None})
    for i, (m, handle) in enumerate(zip(rig.muscles, scene.muscles, strict=True)):
        pts = np.asarray(handle.points).reshape(-1, 3)
        # Its span: the rod points at span_start..span_end, offset by at most the offset.
        s_nodes = np.linspace(0.0, grid.length_m, len(rod))
        ends = np.column_stack([np.interp([m.span_start_m, m.span_end_m], s_nodes, rod[:, k])
                                for k in (0, 1)])
        first, last = np.asarray(handle.points)[0, 0], np.asarray(handle.points)[-1, 1]
        for got, want in ((first, ends[0]), (last, ends[1])):
            assert np.hypot(got[0] - want[0], (CLAMP_HEIGHT_M - got[2]) - want[1]) == \
                pytest.approx(m.offset_m, abs=1e-6)  # float32 in viser
        np.testing.assert_allclose(pts[:, 1], 0.0)  # the arm's plane
        # Its side: a +1 muscle on the +y side of the centreline (it bends the rod toward it).
        mid_s = 0.5 * (m.span_start_m + m.span_end_m)
        centre_y = np.interp(mid_s, s_nodes, rod[:, 0])
        middle = np.asarray(handle.points)[len(handle.points) // 2, 0]
        assert np.sign(middle[0] - centre_y) == m.side
        colour = np.asarray(handle.colors).reshape(-1, 3)
        want = viser_rgb(muscle_colour(i, [1.0, 0.0, 0.5, 0.0][i]))
        assert (colour == want).all(), (m.name, colour[0], want)
    base_z = _world_z_range(scene.muscles[0])
    tip_z = _world_z_range(scene.muscles[2])
    assert base_z[0] > tip_z[1] - 1e-9, "the base section's muscle is above the tip's"


@pytest.mark.parametrize("scene", ["sim.toml"], indirect=True)
def test_two_muscles_run_the_whole_rod_on_opposite_sides(scene):
    assert len(scene.muscles) == 2
    grid = scene.lab.rig.grid
    rod = centreline(grid, np.zeros(grid.n))
    scene.update({"points_m": rod.tolist(), "command_kpa": [0.0, 30.0],
                  "theta_markers_rad": None, "target_markers_rad": None})
    a, b = (np.asarray(h.points).reshape(-1, 3) for h in scene.muscles)
    np.testing.assert_allclose(a[:, 0], 0.018, atol=1e-6)
    np.testing.assert_allclose(b[:, 0], -0.018, atol=1e-6)
    for pts in (a, b):
        np.testing.assert_allclose([pts[:, 2].max(), pts[:, 2].min()],
                                   [CLAMP_HEIGHT_M, CLAMP_HEIGHT_M - 0.3], atol=1e-6)
    assert (np.asarray(scene.muscles[1].colors) == viser_rgb(muscle_colour(1, 1.0))).all()
    assert (np.asarray(scene.muscles[0].colors) == viser_rgb(muscle_colour(0, 0.0))).all()
    # A snapshot with fewer pressures than muscles (an old record) draws the rest vented.
    scene.update({"points_m": rod.tolist(), "command_kpa": [30.0],
                  "theta_markers_rad": None, "target_markers_rad": None})
    assert (np.asarray(scene.muscles[1].colors) == viser_rgb(muscle_colour(1, 0.0))).all()


@pytest.mark.parametrize("scene", ["sim.toml"], indirect=True)
def test_a_playback_instant_without_an_estimate_hides_the_arm(scene):
    """It showed whatever was drawn before (the live arm, pressurised) at that instant."""
    grid = scene.lab.rig.grid
    live = {"points_m": centreline(grid, np.full(grid.n, 0.8)).tolist(),
            "command_kpa": [20.0, 0.0], "theta_markers_rad": None, "target_markers_rad": None}
    scene.update(live)
    assert scene.backbone.visible and all(m.visible for m in scene.muscles)
    scene.update({**live, "points_m": None}, playback=True)
    assert not scene.backbone.visible and not any(m.visible for m in scene.muscles)
    assert not scene.markers.visible
    scene.update(live, playback=True)
    assert scene.backbone.visible and all(m.visible for m in scene.muscles)
    # Live, a period without an estimate keeps the last shape (it is a frame late at most).
    scene.update({**live, "points_m": None})
    assert scene.backbone.visible


@pytest.mark.parametrize("scene", ["sim.toml"], indirect=True)
def test_the_camera_frames_the_arms_whole_height(scene):
    """From the front, level with the middle of the arm's height: the clamp (and an arm curled
    up to it) and the straight-hanging tip both in the view, with a margin; it sat in the top
    half of viser's default 75 degree view."""
    from app.server.viz import FOV_DEG

    cam = scene.server.initial_camera
    pos, look = np.asarray(cam.position), np.asarray(cam.look_at)
    length = scene.lab.rig.grid.length_m
    assert pos[0] == look[0] == 0.0 and pos[2] == pytest.approx(look[2])  # level, in front
    assert cam.fov == pytest.approx(np.deg2rad(FOV_DEG))
    half_height = -pos[1] * np.tan(0.5 * cam.fov)
    top, bottom = look[2] + half_height, look[2] - half_height
    assert top >= CLAMP_HEIGHT_M + 0.06 and bottom <= CLAMP_HEIGHT_M - length - 0.02
    # Filled: the arm's length is most of the view's height.
    assert length / (top - bottom) > 0.7


@pytest.mark.parametrize("record", [True, False])
def test_a_trial_is_recorded_for_its_replay_only_when_replays_are_on(record, tmp_path):
    """settings.viser_replays: off, a trial's snapshots draw the scene and keep no recording
    (viser's serializer holds every message of the trial in the web process)."""
    lab = _lab(ROOT / "rigs" / "sim.toml")
    lab.replay_path = lambda tid: tmp_path / f"trial_{tid}.viser"
    view = SceneView(lab, port=0, record=record)
    try:
        view._track_recording({"trial": {"id": 7}})
        assert (view._recording is not None) == record
        view._track_recording({"trial": None})  # the trial ended
        assert view._recording is None
        assert (tmp_path / "trial_7.viser").is_file() == record
    finally:
        view.server.stop()
