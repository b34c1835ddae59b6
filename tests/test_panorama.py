import math

import numpy as np
import pytest

from photocal.camera import Camera
from photocal.panorama import Panorama, crop_from_panorama, load_panorama


def _transition_rows(column: np.ndarray) -> list[float]:
    """Sub-pixel rows (continuous, pixel centres at +0.5) where a column crosses 0.5."""
    out = []
    for i in range(len(column) - 1):
        a, b = column[i], column[i + 1]
        if (a - 0.5) * (b - 0.5) < 0:
            out.append(i + 0.5 + (a - 0.5) / (a - b))
    return out


def test_horizon_lands_where_geometry_predicts(two_colour_pano):
    rng = np.random.default_rng(0)
    worst = 0.0
    checked = 0
    for _ in range(60):
        vfov = math.radians(rng.uniform(15, 100))
        pitch = math.radians(rng.uniform(-35, 35))
        roll = math.radians(rng.uniform(-30, 30))
        w, h = int(rng.integers(80, 320)), int(rng.integers(60, 240))
        cam = Camera.from_vfov(w, h, vfov, pitch, roll)
        crop = crop_from_panorama(two_colour_pano, cam, yaw=rng.uniform(-math.pi, math.pi))
        (x0, y0), (x1, y1) = cam.horizon_endpoints()
        for x in range(0, w, 7):
            u = x + 0.5
            predicted = y0 + (y1 - y0) * u / w
            if not 2 < predicted < h - 2:
                continue
            rows = _transition_rows(crop[:, x, 0])
            assert len(rows) == 1
            worst = max(worst, abs(rows[0] - predicted))
            checked += 1
    assert checked > 300
    assert worst < 1.0, worst


def _field(d):
    """A smooth function of the direction on the sphere (no seam, no pole singularity)."""
    a = np.array([0.3, 0.5, -0.2])
    b = np.array([-0.4, 0.1, 0.6])
    v = 0.5 + 0.25 * (d @ a) + 0.2 * (d @ b) ** 2
    return np.repeat(v[..., None], 3, -1).astype(np.float32)


def _smooth_pano(w=512):
    lon = (np.arange(w) + 0.5) / w * 2 * np.pi - np.pi
    lat = np.pi / 2 - (np.arange(w // 2) + 0.5) / (w // 2) * np.pi
    lon, lat = np.meshgrid(lon, lat)
    d = np.stack([np.cos(lat) * np.sin(lon), np.sin(lat), np.cos(lat) * np.cos(lon)], -1)
    return _field(d)


def test_seamless_across_the_180_degree_seam():
    img = _smooth_pano()
    pano = Panorama(img)
    rolled = Panorama(np.roll(img, img.shape[1] // 2, axis=1))
    cam = Camera.from_vfov(200, 150, math.radians(70), math.radians(10), math.radians(5))
    across = crop_from_panorama(pano, cam, yaw=math.pi)  # straddles the seam
    centred = crop_from_panorama(rolled, cam, yaw=0.0)
    assert np.abs(across - centred).max() < 1e-3


@pytest.mark.parametrize("pitch_deg, yaw_deg", [(89, 0), (-89, 120), (0, 180), (30, -179)])
def test_crop_matches_the_sphere_everywhere(pitch_deg, yaw_deg):
    """Crops over the poles and the seam match the spherical function the panorama holds."""
    from photocal.panorama import crop_directions

    pano = Panorama(_smooth_pano())
    cam = Camera.from_vfov(120, 90, math.radians(60), math.radians(pitch_deg), 0.1)
    crop = crop_from_panorama(pano, cam, math.radians(yaw_deg))
    truth = _field(crop_directions(cam, math.radians(yaw_deg)))
    assert np.abs(crop - truth).max() < 0.01


def test_antialiasing_of_a_small_crop_from_a_big_panorama():
    yy, xx = np.mgrid[0:2048, 0:4096]
    checker = ((xx + yy) % 2).astype(np.float32)[..., None].repeat(3, -1)
    pano = Panorama(checker)
    cam = Camera.from_vfov(64, 48, math.radians(60), math.radians(5), 0.0)
    filtered = crop_from_panorama(pano, cam)
    aliased = crop_from_panorama(pano, cam, antialias=False)
    assert abs(filtered.mean() - 0.5) < 0.02
    assert filtered.std() < 0.03
    assert aliased.std() > 0.1  # the test can fail: unfiltered sampling aliases


def test_crop_size_and_ldr_file(tmp_path):
    from PIL import Image

    img = (_smooth_pano(256) * 255).astype(np.uint8)
    Image.fromarray(img).save(tmp_path / "pano.jpg")
    pano = load_panorama(tmp_path / "pano.jpg")
    assert not pano.hdr and pano.width == 256
    crop = crop_from_panorama(pano, Camera.from_vfov(33, 17, 1.0, 0.1, 0.2))
    assert crop.shape == (17, 33, 3)
    assert 0.0 <= crop.min() and crop.max() <= 1.0


def test_bad_panoramas(tmp_path):
    from PIL import Image

    with pytest.raises(ValueError, match="2:1"):
        Panorama(np.zeros((100, 100, 3), np.float32))
    Image.fromarray(np.zeros((100, 300, 3), np.uint8)).save(tmp_path / "wide.png")
    with pytest.raises(ValueError, match="2:1"):
        load_panorama(tmp_path / "wide.png")
    with pytest.raises(ValueError, match="no such file"):
        load_panorama(tmp_path / "missing.exr")
    (tmp_path / "garbage.jpg").write_bytes(b"\xff\xd8\xff not really a jpeg" * 10)
    with pytest.raises(ValueError, match="garbage.jpg"):
        load_panorama(tmp_path / "garbage.jpg")
    (tmp_path / "bad.exr").write_bytes(b"v/1\x01" + b"\x00" * 50)
    with pytest.raises(ValueError, match="bad.exr"):
        load_panorama(tmp_path / "bad.exr")


@pytest.mark.parametrize("vfov_deg", [0.0, 180.0, -5.0])
def test_impossible_crop_parameters(two_colour_pano, vfov_deg):
    with pytest.raises(ValueError, match="field of view"):
        Camera.from_vfov(64, 48, math.radians(vfov_deg), 0.0, 0.0)
