import math

import numpy as np
import pytest
from manhattan import manhattan_image

from photocal.camera import Camera
from photocal.lines import calibrate_from_lines, detect_segments


@pytest.mark.parametrize(
    "vfov,pitch,roll,yaw",
    [(50, 5, -3, 35), (70, -15, 10, 20), (40, 20, 2, 45), (90, -30, -20, 30), (30, 2, 5, 40)],
)
def test_recovers_a_manhattan_camera(vfov, pitch, roll, yaw):
    cam = Camera.from_vfov(640, 480, *(math.radians(a) for a in (vfov, pitch, roll)))
    res = calibrate_from_lines(manhattan_image(cam, seed=1, yaw_deg=yaw))
    assert res.ok, res.reason
    assert math.degrees(res.roll) == pytest.approx(roll, abs=0.3)
    assert math.degrees(res.pitch) == pytest.approx(pitch, abs=0.5)
    assert math.degrees(res.vfov) == pytest.approx(vfov, abs=1.5)
    assert res.focal_px == pytest.approx(cam.focal_px, rel=0.05)


def test_portrait_and_large_images_keep_their_geometry():
    cam = Camera.from_vfov(1200, 1800, math.radians(60), math.radians(-8), math.radians(6))
    res = calibrate_from_lines(manhattan_image(cam, seed=2, n=200))
    assert res.ok, res.reason
    assert math.degrees(res.roll) == pytest.approx(6, abs=0.3)
    assert math.degrees(res.pitch) == pytest.approx(-8, abs=0.5)
    assert math.degrees(res.vfov) == pytest.approx(60, abs=1.5)


def test_no_lines_is_a_failure_not_a_guess():
    rng = np.random.default_rng(0)
    blank = np.full((480, 640, 3), 128, np.uint8)
    noise = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    for img in (blank, noise):
        res = calibrate_from_lines(img)
        assert res.vfov is None and res.pitch is None and res.reason
    assert len(detect_segments(blank)[0]) == 0


def test_verticals_alone_give_roll_but_no_focal_length():
    """Only vertical lines: roll is known, pitch and field of view are not."""
    cam = Camera.from_vfov(640, 480, math.radians(55), math.radians(0), math.radians(7))
    img = np.full((480, 640, 3), 200, np.uint8)
    import cv2

    for x in np.linspace(-6, 6, 25):
        ends = np.array([[x, -1.5, 10.0], [x, 1.5, 10.0]])
        p1, p2 = (tuple(int(round(c)) for c in p) for p in cam.world_to_pixels(ends))
        cv2.line(img, p1, p2, (30, 30, 30), 2, cv2.LINE_AA)
    res = calibrate_from_lines(img)
    assert res.roll is not None and math.degrees(res.roll) == pytest.approx(7, abs=0.3)
    assert res.pitch is None and res.vfov is None and "focal" in res.reason
