import math

import numpy as np
import pytest

from photocal.camera import Camera, pitch_to_rho
from photocal.data.augment import zoom_crop
from photocal.panorama import crop_from_panorama, load_panorama

FIXTURE = __import__("pathlib").Path(__file__).parents[1] / "fixtures" / "courtyard.exr"


def _label(cam: Camera, pitch: float, roll: float) -> dict:
    rho = float(pitch_to_rho(pitch, cam.vfov))
    return {
        "vfov": cam.vfov,
        "pitch": pitch,
        "roll": roll,
        "rho": rho,
        "rho_clipped": rho,
        "width": cam.width,
        "height": cam.height,
    }


@pytest.mark.parametrize("w, h, scale", [(80, 60, 0.7), (45, 36, 0.6), (40, 53, 0.85)])
def test_a_zoomed_crop_is_the_panorama_seen_by_its_new_camera(w, h, scale):
    """The zoomed centre must equal a fresh render with the adjusted label's camera."""
    pano = load_panorama(FIXTURE)
    vfov, pitch, roll, yaw = math.radians(60), math.radians(12), math.radians(-7), 0.8
    cam = Camera.from_vfov(w, h, vfov, pitch, roll)
    image = crop_from_panorama(pano, cam, yaw)
    zoomed, label = zoom_crop(image, _label(cam, pitch, roll), scale, 1.6, 0.2)
    assert zoomed.shape[:2] == (label["height"], label["width"])
    assert abs(label["height"] / h - scale) < 2 / h and label["vfov"] < vfov
    fresh = crop_from_panorama(
        pano, Camera.from_vfov(label["width"], label["height"], label["vfov"], pitch, roll), yaw
    )
    np.testing.assert_allclose(zoomed, fresh, rtol=1e-4, atol=1e-5)
    # Pitch and roll stay; the offset follows the narrower view.
    assert label["pitch"] == pitch and label["roll"] == roll
    assert label["rho"] == pytest.approx(float(pitch_to_rho(pitch, label["vfov"])), abs=1e-9)


def test_zoom_that_would_leave_the_label_ranges_changes_nothing():
    cam = Camera.from_vfov(60, 40, math.radians(50), math.radians(40), 0.0)
    image = np.zeros((40, 60, 3), np.uint8)
    label = _label(cam, math.radians(40), 0.0)  # rho about -1.8 already
    assert zoom_crop(image, label, 0.7, 1.6, 0.2)[1] is label  # offset out of range
    flat = _label(cam, 0.0, 0.0)
    assert zoom_crop(image, flat, 0.7, 1.6, math.radians(45))[1] is flat  # vFoV under range
    assert zoom_crop(image[:20], flat, 0.7, 1.6, 0.2, min_height=16)[1] is flat  # too small
    assert zoom_crop(image, flat, 0.7, 1.6, 0.2)[1] is not flat
