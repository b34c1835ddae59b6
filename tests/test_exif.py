import math

import pytest

from photocal.exif import exif_crop_warning, exif_vfov


def test_35mm_equivalent_is_a_diagonal_equivalent():
    # 3:2 photo: the diagonal rule gives exactly the 24 mm-height rule of DESIGN.md.
    assert exif_vfov({0xA405: 50}, 3000, 2000) == pytest.approx(2 * math.atan(12 / 50))
    # 4:3 photo of the same 35 mm equivalent: a taller vertical field of view.
    v43 = exif_vfov({0xA405: 50}, 4000, 3000)
    assert v43 == pytest.approx(2 * math.atan(21.633 / 50 * 3 / 5), rel=1e-4)


def test_focal_length_with_focal_plane_resolution():
    # 4.2 mm lens, 1000 px per mm along the height (unit: mm), 4000x3000 sensor image.
    exif = {0x920A: 4.2, 0xA20E: 1000.0, 0xA20F: 1000.0, 0xA210: 4, 0xA002: 4000, 0xA003: 3000}
    assert exif_vfov(exif, 4000, 3000) == pytest.approx(2 * math.atan(3000 / (2 * 4200)))
    # A half-size copy of the same photo: same field of view.
    assert exif_vfov(exif, 2000, 1500) == pytest.approx(exif_vfov(exif, 4000, 3000))


def test_no_prior_without_tags():
    assert exif_vfov({}, 100, 100) is None
    assert exif_vfov({0x920A: 35.0}, 100, 100) is None  # focal length alone is not enough
    assert exif_vfov({0xA405: 0}, 100, 100) is None


def test_crop_warning():
    assert exif_crop_warning({0xA002: 4000, 0xA003: 3000}, 2000, 1500) is None
    assert "cropped" in exif_crop_warning({0xA002: 4000, 0xA003: 3000}, 1500, 1500)
