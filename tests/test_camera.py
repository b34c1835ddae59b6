import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from photocal.camera import (
    Camera,
    bp_to_rho,
    focal_to_vfov,
    horizon_endpoints,
    horizon_offset,
    perspective_field,
    pitch_from_horizon_offset,
    pitch_to_rho,
    project,
    rho_to_bp,
    rho_to_pitch,
    rotation_matrix,
    unproject,
    vfov_to_focal,
)

vfovs = st.floats(0.05, 3.0)
pitches = st.floats(-1.4, 1.4)
rolls = st.floats(-1.5, 1.5)
heights = st.integers(16, 5000)


@given(vfovs, heights)
def test_focal_vfov_round_trip(vfov, h):
    assert math.isclose(focal_to_vfov(vfov_to_focal(vfov, h), h), vfov, rel_tol=1e-9)


@given(pitches, vfovs)
def test_horizon_offset_round_trip(pitch, vfov):
    off = horizon_offset(pitch, vfov)
    assert math.isclose(pitch_from_horizon_offset(off, vfov), pitch, abs_tol=1e-9)
    assert math.isclose(rho_to_pitch(pitch_to_rho(pitch, vfov), vfov), pitch, abs_tol=1e-9)


@given(st.floats(-5, 5), rolls)
def test_bp_rho_round_trip(rho, roll):
    assert math.isclose(bp_to_rho(rho_to_bp(rho, roll), roll), rho, abs_tol=1e-9)


def test_paper_midpoint_formula_at_zero_roll():
    # The paper's b_p = 2 f tan(theta), f in image heights, theta > 0 looking down (its sign);
    # photocal's pitch is positive up, so b_p = -2 f tan(pitch).
    cam = Camera.from_vfov(640, 480, math.radians(60), math.radians(-10), 0.0)
    f_h = cam.focal_px / cam.height
    assert math.isclose(cam.b_p, 2 * f_h * math.tan(-cam.pitch), rel_tol=1e-9)
    assert math.isclose(cam.rho, cam.b_p, rel_tol=1e-12)
    assert cam.horizon_offset > 0  # looking down: horizon above the centre


@given(pitches, rolls)
def test_rotation_conventions(pitch, roll):
    r = rotation_matrix(pitch, roll)
    assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert math.isclose(np.linalg.det(r), 1.0, abs_tol=1e-12)
    axis_world = r.T @ np.array([0.0, 0.0, 1.0])
    assert math.isclose(math.asin(axis_world[1]), pitch, abs_tol=1e-9)  # elevation == pitch


def test_pitch_up_puts_horizon_below_centre_and_roll_ccw():
    cam = Camera.from_vfov(800, 600, math.radians(50), math.radians(10), math.radians(5))
    (_, yl), (_, yr) = cam.horizon_endpoints()
    assert yl > 300 and yr > 300  # below the centre (rows grow downwards)
    assert yr < yl  # right end higher: positive roll
    assert math.isclose(math.atan2(yl - yr, 800), math.radians(5), abs_tol=1e-12)


@settings(max_examples=200)
@given(vfovs, pitches, rolls, st.integers(32, 4000), st.integers(32, 4000))
def test_horizon_endpoints_lie_on_projected_horizon(vfov, pitch, roll, w, h):
    cam = Camera.from_vfov(w, h, vfov, pitch, roll)
    # World directions on the horizon, in front of the camera.
    lon = np.linspace(-1.2, 1.2, 41) * min(cam.hfov / 2 + 0.3, 1.5)
    dirs = np.stack([np.sin(lon), np.zeros_like(lon), np.cos(lon)], -1)
    pix = cam.world_to_pixels(dirs)
    pix = pix[np.isfinite(pix).all(-1)]
    if len(pix) < 2 or abs(math.cos(roll)) < 1e-3:
        return
    (x0, y0), (x1, y1) = horizon_endpoints(pitch, roll, cam.focal_px, w, h)
    # Distance of each projected point to the line through the endpoints (relative to size).
    d = np.abs((x1 - x0) * (y0 - pix[:, 1]) - (x0 - pix[:, 0]) * (y1 - y0)) / math.hypot(
        x1 - x0, y1 - y0
    )
    assert np.all(d < 1e-6 * max(w, h, cam.focal_px) * (1 + np.abs(pix).max() / max(w, h)))


@given(vfovs, st.integers(16, 4000), st.integers(16, 4000), st.floats(0, 1), st.floats(0, 1))
def test_project_unproject_round_trip(vfov, w, h, fu, fv):
    f = float(vfov_to_focal(vfov, h))
    px = np.array([fu * w, fv * h])
    d = unproject(px, f, w, h)
    assert math.isclose(np.linalg.norm(d), 1.0, rel_tol=1e-12)
    assert np.allclose(project(d, f, w, h), px, atol=1e-6 * max(w, h))


@given(vfovs, pitches, rolls)
def test_world_pixel_round_trip(vfov, pitch, roll):
    cam = Camera.from_vfov(640, 480, vfov, pitch, roll)
    px = np.array([[10.5, 20.25], [320, 240], [639, 479]])
    assert np.allclose(cam.world_to_pixels(cam.pixels_to_world(px)), px, atol=1e-6)


def test_principal_point_and_k():
    cam = Camera.from_vfov(640, 480, math.radians(90), 0.0, 0.0)
    assert np.allclose(cam.K, [[240, 0, 320], [0, 240, 240], [0, 0, 1]])
    assert np.allclose(project(np.array([0, 0, 1.0]), cam.focal_px, 640, 480), [320, 240])
    # Up in the world (camera level) projects above the centre.
    assert cam.world_to_pixels(np.array([0, 0.1, 1.0]))[1] < 240


def test_impossible_cameras_raise():
    import pytest

    for vfov in (0.0, math.pi, -0.1, float("nan")):
        with pytest.raises(ValueError, match="field of view|finite"):
            Camera.from_vfov(64, 48, vfov, 0.0, 0.0)
    with pytest.raises(ValueError, match="pitch"):
        Camera.from_vfov(64, 48, 1.0, math.pi / 2, 0.0)


@settings(max_examples=100)
@given(st.floats(0.3, 2.0), st.floats(-1.2, 1.2), rolls)
def test_perspective_field_follows_the_camera(vfov, pitch, roll):
    w, h = 640, 480
    cam = Camera.from_vfov(w, h, vfov, pitch, roll)
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [w, h], (50, 2))
    lat, up = perspective_field(px, pitch, roll, cam.focal_px, w, h)
    # Latitude: the elevation of each pixel's world ray.
    rays = cam.pixels_to_world(px)
    assert np.allclose(lat, np.arcsin(rays[:, 1] / np.linalg.norm(rays, axis=1)), atol=1e-9)
    # Up: a point a little above each pixel's ray point moves that way in the image.
    moved = cam.world_to_pixels(
        rays / np.linalg.norm(rays, axis=1, keepdims=True) + [0.0, 1e-6, 0.0]
    )
    step = (moved - px) / np.linalg.norm(moved - px, axis=1, keepdims=True)
    assert np.allclose(up, step, atol=1e-4)


def test_perspective_field_at_the_centre_and_on_the_horizon():
    pitch, roll, w, h = math.radians(10), math.radians(20), 64, 48
    f = float(vfov_to_focal(math.radians(50), h))
    lat, up = perspective_field(np.array([w / 2, h / 2]), pitch, roll, f, w, h)
    assert math.isclose(lat, pitch, abs_tol=1e-12)
    assert np.allclose(up, [-math.sin(roll), -math.cos(roll)])  # v points down
    ends = np.array(horizon_endpoints(pitch, roll, f, w, h))
    assert np.allclose(perspective_field(ends, pitch, roll, f, w, h)[0], 0.0, atol=1e-12)
