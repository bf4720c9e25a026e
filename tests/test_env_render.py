"""Offscreen rendering of uturn-v0: frames, scale, overlays, headless SDL."""

from __future__ import annotations

import os
import subprocess
import sys

import gymnasium
import numpy as np
import pytest

import highway_uturn  # noqa: F401
from highway_uturn.rendering import ASPHALT, EV_COLOR, GRASS, HV_COLORS, POST, Camera, Polyline, ScalarField

OPTIONS = {"hv_x": [-3.0, -8.0], "hv_modes": ["cooperative", "adversarial"]}


@pytest.fixture
def env():
    env = gymnasium.make("uturn-v0", render_mode="rgb_array").unwrapped
    env.reset(seed=0, options=OPTIONS)
    yield env
    env.close()


def pixel(frame, camera, xy):
    px, py = camera.to_px(np.asarray(xy, dtype=float))
    return tuple(int(c) for c in frame[int(round(py)), int(round(px))])


def test_frame_is_rgb_not_blank_and_shows_everything_where_it_is(env):
    env.step([0.3, 0.2])
    frame = env.render()
    cam = env._renderer.camera
    assert frame.shape == (env.config["screen_height"], env.config["screen_width"], 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 5
    assert pixel(frame, cam, env.vehicle.position) == EV_COLOR
    for hv in env.hvs:
        assert pixel(frame, cam, hv.position) == HV_COLORS[hv.mode]
    for post in env.road.objects:
        assert pixel(frame, cam, post.position) == POST
    assert pixel(frame, cam, [-5.0, 1.1]) == ASPHALT
    assert pixel(frame, cam, [-5.0, 2.0]) == GRASS
    # North up: the upper (westbound) lane is in the upper half of the image.
    assert cam.to_px(np.array([0.0, 0.75]))[1] < frame.shape[0] / 2


def test_vehicles_are_drawn_to_scale(env):
    frame = env.render()
    cam = env._renderer.camera
    hv = env.hvs[0]  # heading east: 1.0 m long, 0.4 m wide
    row = int(round(cam.to_px(hv.position)[1]))
    centre = int(round(cam.to_px(hv.position)[0]))
    window = frame[row, centre - 40 : centre + 40]
    body = np.nonzero(np.any(window != ASPHALT, axis=1))[0]  # body, heading wedge and outline
    assert body.max() - body.min() + 1 == pytest.approx(hv.LENGTH * cam.scaling, abs=2)
    column = frame[:, centre]
    rows = np.nonzero(np.all(column == HV_COLORS[hv.mode], axis=1))[0]
    assert rows.max() - rows.min() + 1 + 2 == pytest.approx(hv.WIDTH * cam.scaling, abs=2)


def test_polylines_overlay_persist_blend_and_clear(env):
    base = env.render()
    cam = env._renderer.camera
    line = Polyline(np.array([[-8.0, 1.9], [8.0, 1.9]]), color=(255, 0, 0), alpha=1.0, width_px=3)
    faint = Polyline(np.array([[-8.0, -1.9], [8.0, -1.9]]), color=(255, 0, 0), alpha=0.5, width_px=3)
    env.set_overlays(polylines=[line, faint])
    drawn = env.render()
    assert pixel(drawn, cam, [0.0, 1.9]) == (255, 0, 0)
    blended = np.array(pixel(drawn, cam, [0.0, -1.9]))
    np.testing.assert_allclose(blended, (np.array(GRASS) + np.array([255, 0, 0])) / 2, atol=2)
    env.step([0.0, 0.0])
    assert pixel(env.render(), cam, [0.0, 1.9]) == (255, 0, 0)  # persists
    env.set_overlays(polylines=None)
    row = int(round(cam.to_px(np.array([0.0, 1.9]))[1]))
    np.testing.assert_array_equal(env.render()[row - 3 : row + 4], base[row - 3 : row + 4])


def test_scalar_field_is_drawn_as_contours(env):
    x, y = np.linspace(-10, 12, 45), np.linspace(-2.4, 2.4, 25)
    values = np.broadcast_to(y[:, None], (y.size, x.size))  # contours are horizontal lines
    field = ScalarField(x, y, values, levels=[1.95], colors=[(0, 0, 255)])
    env.set_overlays(scalar_field=field)
    frame = env.render()
    cam = env._renderer.camera
    assert pixel(frame, cam, [-4.0, 1.95]) == (0, 0, 255)
    env.set_overlays(polylines=[Polyline(np.array([[0.0, 0.0], [1.0, 1.0]]))])  # field kept
    assert pixel(env.render(), cam, [-4.0, 1.95]) == (0, 0, 255)
    env.clear_overlays()
    assert pixel(env.render(), cam, [-4.0, 1.95]) == GRASS


@pytest.mark.parametrize(
    "make, words",
    [(lambda: Polyline(np.zeros((1, 2))), "shape"), (lambda: Polyline(np.zeros((3, 2)), alpha=2.0), "alpha"),
     (lambda: Polyline(np.zeros((3, 2)), color=(0, 0, 300)), "RGB"),
     (lambda: ScalarField(np.arange(3.0), np.arange(2.0), np.zeros((3, 2)), [0.0]), "shape"),
     (lambda: ScalarField(np.arange(3.0), np.arange(2.0), np.zeros((2, 3)), []), "levels")],
)  # fmt: skip
def test_bad_overlays_raise_value_error(make, words):
    with pytest.raises(ValueError, match=words):
        make()


def test_set_overlays_rejects_wrong_types(env):
    with pytest.raises(ValueError):
        env.set_overlays(polylines=[np.zeros((2, 2))])
    with pytest.raises(ValueError):
        env.set_overlays(scalar_field=np.zeros((2, 2)))


def test_camera_maps_world_to_pixels_north_up():
    cam = Camera(center=(1.0, 0.0), scaling=10.0, width=100, height=50)
    np.testing.assert_allclose(cam.to_px(np.array([1.0, 0.0])), [50.0, 25.0])
    np.testing.assert_allclose(cam.to_px(np.array([2.0, 1.0])), [60.0, 15.0])


def test_render_without_mode_warns_and_returns_none():
    env = gymnasium.make("uturn-v0").unwrapped
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render mode"):
        assert env.render() is None


def test_frames_are_not_black_under_the_dummy_video_driver():
    code = (
        "import gymnasium, highway_uturn\n"
        "env = gymnasium.make('uturn-v0', render_mode='rgb_array'); env.reset(seed=0)\n"
        "frame = env.render(); print(int(frame.max()), int(frame.std() > 10))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], env={**os.environ, "SDL_VIDEODRIVER": "dummy"},
        capture_output=True, text=True, check=True, timeout=120,
    )  # fmt: skip
    assert out.stdout.split()[-2:] == ["255", "1"]
