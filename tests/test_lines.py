import math
import threading

import numpy as np
import pytest
from manhattan import manhattan_image

from photocal.camera import Camera
from photocal.lines import DETECTORS, calibrate_from_lines, detect_segments, homogeneous_lines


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
    for detector in DETECTORS:
        assert len(detect_segments(blank, detector=detector)[0]) == 0


@pytest.mark.parametrize("detector", DETECTORS)
def test_each_detector_finds_the_edges_drawn_and_no_others(detector):
    """Both detectors give segments lying on the drawn edges, to a fraction of a pixel."""
    import cv2

    img = np.full((480, 640, 3), 190, np.uint8)
    drawn = [((40, 60), (600, 110)), ((100, 420), (520, 300)), ((320, 40), (340, 440))]
    for p1, p2 in drawn:
        cv2.line(img, p1, p2, (40, 40, 40), 3, cv2.LINE_AA)
    seg, scale = detect_segments(img, detector=detector)
    assert scale == 1.0 and len(seg) >= len(drawn)
    truth = homogeneous_lines(np.array([[*p1, *p2] for p1, p2 in drawn], float))
    # px from each segment's two ends to each drawn edge's line: (N, edges)
    dist = np.maximum(
        *(np.abs(np.c_[e, np.ones(len(e))] @ truth.T) for e in (seg[:, :2], seg[:, 2:]))
    )
    assert np.all(dist.min(1) < 3.0)  # every segment lies on a drawn edge (its half-width)
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    assert np.all(np.diff(length) <= 0)  # longest first
    for i, (p1, p2) in enumerate(drawn):  # and every edge is found along most of its length
        assert length[dist.argmin(1) == i].sum() > 0.8 * math.dist(p1, p2)


def test_an_unknown_detector_is_named():
    with pytest.raises(ValueError, match="'hough'"):
        detect_segments(np.zeros((8, 8), np.uint8), detector="hough")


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


def test_an_opencv_without_contrib_is_named_with_its_mend(monkeypatch, capsys):
    """Another OpenCV wheel can hide the contrib modules: one line says so, and how to mend it."""
    import cv2

    from photocal import lines
    from photocal.calibrator import example_photo_path
    from photocal.cli import main

    monkeypatch.delattr(cv2, "ximgproc")
    monkeypatch.setattr(lines, "_DETECTORS", threading.local())
    with pytest.raises(RuntimeError, match="pip install opencv-contrib-python-headless"):
        detect_segments(np.zeros((8, 8), np.uint8), detector="fld")
    assert main(["calibrate", str(example_photo_path())]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cv2.ximgproc" in err
