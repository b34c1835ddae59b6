import math
from pathlib import Path

import pytest

from photocal.exif import exif_crop_warning, exif_prior, exif_vfov


def test_35mm_equivalent_is_a_diagonal_equivalent():
    # 3:2 photo: the diagonal rule gives exactly the 24 mm-height rule of docs/CONVENTIONS.md.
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


def test_the_prior_is_used_only_where_the_file_is_consistent_with_it():
    f35 = {0xA405: 26}
    # Same dimensions, or a uniform scaling: used.
    assert exif_prior({**f35, 0xA002: 4288, 0xA003: 3216}, 4288, 3216)[0] is not None
    v, note = exif_prior({**f35, 0xA002: 4288, 0xA003: 3216}, 640, 480)
    assert v == pytest.approx(exif_vfov(f35, 640, 480)) and note is None
    # Portrait after orientation: the recorded dimensions are the sensor's landscape ones.
    assert exif_prior({**f35, 0xA002: 4288, 0xA003: 3216}, 480, 640)[0] is not None
    # A crop to another aspect: not used, and said.
    v, note = exif_prior({**f35, 0xA002: 4288, 0xA003: 3216}, 640, 400)
    assert v is None and "cropped" in note and "not used" in note
    # Aspect within 1 %: a rounding of the resize, used.
    assert exif_prior({**f35, 0xA002: 4288, 0xA003: 3216}, 641, 479)[0] is not None
    # No dimensions to check: not used, and said.
    v, note = exif_prior(f35, 640, 480)
    assert v is None and "no pixel dimensions" in note
    # No focal length: no prior, only the crop warning where there is one.
    assert exif_prior({0xA002: 4288, 0xA003: 3216}, 640, 480) == (None, None)
    assert "cropped" in exif_prior({0xA002: 4288, 0xA003: 3216}, 640, 400)[1]


# Real camera JPEGs (geovisio's MIT-licensed test data, downscaled; tests/fixtures/README.md).
FIXTURES = Path(__file__).parent / "fixtures"


@pytest.mark.parametrize(
    "name,vfov_deg",
    [
        ("olympus-sp720uz.jpg", 53.0),  # FocalLengthIn35mmFilm 26 mm, 4:3
        ("canon-6d.jpg", 37.8),  # FocalLength 35 mm at 1140 px/cm on the focal plane, 3:2
    ],
)
def test_real_camera_photos_get_their_exif_field_of_view_with_no_flag(name, vfov_deg):
    from photocal import Calibrator

    est = Calibrator.load().calibrate(FIXTURES / name)
    assert est.vfov_source == "exif"
    assert est.vfov_deg == pytest.approx(vfov_deg, abs=1.0)
    assert not any("EXIF" in w for w in est.warnings)


def test_a_crop_to_another_aspect_falls_back_to_the_photo_with_a_warning():
    from photocal import Calibrator

    # 2400x1500 out of the Olympus' 4288x3216, EXIF kept: its true vFoV is 26.2 deg, not the
    # 53.0 its EXIF implies for the whole frame.
    est = Calibrator.load().calibrate(FIXTURES / "olympus-sp720uz-crop.jpg")
    assert est.vfov_source != "exif"
    assert any("its EXIF focal length is not used" in w for w in est.warnings)
    assert abs(est.vfov_deg - 53.0) > 10


def test_an_exif_value_far_from_what_the_photo_shows_is_flagged(tmp_path):
    from PIL import Image

    from photocal import Calibrator

    # The Olympus photo relabelled as a 300 mm telephoto shot (vFoV 4.6 deg): a crop that keeps
    # the aspect looks like that, and no dimension check can see it.
    im = Image.open(FIXTURES / "olympus-sp720uz.jpg")
    exif = im.getexif()
    exif.get_ifd(0x8769)[0xA405] = 300
    path = tmp_path / "tele.jpg"
    im.save(path, exif=exif.tobytes())
    est = Calibrator.load().calibrate(path)
    assert est.vfov_source == "exif"
    assert any("beyond 3σ" in w and "may be cropped" in w for w in est.warnings)
    assert not any(
        "beyond 3σ" in w
        for w in Calibrator.load().calibrate(FIXTURES / "olympus-sp720uz.jpg").warnings
    )
