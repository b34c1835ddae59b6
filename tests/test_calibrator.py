"""The shipped model on crops, with known cameras, of a scene held out from its training.

``tests/fixtures/courtyard.exr`` is Blender's CC0 'courtyard' world (Poly Haven): one of the
shipped model's test scenes, never seen in training or early stopping.
"""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from photocal import Calibrator
from photocal.bins import default_bins
from photocal.calibrator import LoadedImage
from photocal.camera import Camera, pitch_to_rho
from photocal.data.augment import tonemap
from photocal.data.sampling import sample_cameras
from photocal.panorama import crop_from_panorama, load_panorama

FIXTURE = Path(__file__).parent / "fixtures" / "courtyard.exr"


@pytest.fixture(scope="module")
def calib():
    return Calibrator.load()


@pytest.fixture(scope="module")
def crops():
    """48 crops of 320 px on the long side with Table 1 cameras the source resolves."""
    pano = load_panorama(FIXTURE)
    rng = np.random.default_rng(2024)
    draws = sample_cameras(400, rng)
    keep = (
        (draws["vfov"] > math.radians(25))
        & (draws["vfov"] < math.radians(85))
        & (np.abs(draws["roll"]) < math.radians(30))
        & (np.abs(draws["rho"]) < 1.5)
    )
    out = []
    for i in np.flatnonzero(keep)[:48]:
        a = draws["aspect"][i]
        w, h = (320, round(320 / a)) if a >= 1 else (round(320 * a), 320)
        cam = Camera.from_vfov(w, h, draws["vfov"][i], draws["pitch"][i], draws["roll"][i])
        img = tonemap(crop_from_panorama(pano, cam, rng.uniform(-math.pi, math.pi)), rng)
        out.append((img, cam))
    return out


def _errors(ests, cams):
    return {
        "roll": np.array([abs(e.roll_deg - math.degrees(c.roll)) for e, c in zip(ests, cams)]),
        "pitch": np.array([abs(e.pitch_deg - math.degrees(c.pitch)) for e, c in zip(ests, cams)]),
        "vfov": np.array([abs(e.vfov_deg - math.degrees(c.vfov)) for e, c in zip(ests, cams)]),
    }


def test_shipped_model_on_a_held_out_scene(calib, crops):
    ests = calib.calibrate_batch([img for img, _ in crops])
    cams = [c for _, c in crops]
    err = _errors(ests, cams)
    med = {k: float(np.median(v)) for k, v in err.items()}
    # The constant prior (training median vFoV 48.6, mean pitch -1.1, zero roll) on the crops.
    const = {
        "roll": np.median([abs(math.degrees(c.roll)) for c in cams]),
        "pitch": np.median([abs(math.degrees(c.pitch) + 1.1) for c in cams]),
        "vfov": np.median([abs(math.degrees(c.vfov) - 48.6) for c in cams]),
    }
    assert med["roll"] < 3.0 and med["pitch"] < 6.0 and med["vfov"] < 11.0, med
    assert med["pitch"] < 0.6 * const["pitch"] and med["vfov"] < 0.9 * const["vfov"], (med, const)
    assert all(e.pitch is not None for e in ests)


def test_field_of_view_does_not_follow_sharpness(calib, crops):
    size = calib.preprocess.input_size
    sharp, blurred, downup = [], [], []
    for img, _ in crops:
        h, w = img.shape[:2]
        s = size / max(h, w)
        small = cv2.resize(img, (round(w * s), round(h * s)), interpolation=cv2.INTER_AREA)
        sharp.append(small)
        blurred.append(cv2.GaussianBlur(small, (0, 0), 1.5))
        tiny = cv2.resize(
            small, (small.shape[1] // 4, small.shape[0] // 4), interpolation=cv2.INTER_AREA
        )
        downup.append(cv2.resize(tiny, (small.shape[1], small.shape[0])))
    v = {
        name: np.array([e.vfov_deg for e in calib.calibrate_batch(imgs)])
        for name, imgs in (("sharp", sharp), ("blur", blurred), ("downup", downup))
    }
    # Well inside its error (about 8 deg here): the shipped field-of-view network moves 5.5 and
    # 5.4 deg on these crops (its predecessor, trained on Table 1's cameras alone, 3.4 and 3.7;
    # on the 400 test crops 2.5 and 3.4, docs/BENCHMARKS.md); a network that read the field of
    # view from sharpness would move by its whole range.
    assert np.median(np.abs(v["blur"] - v["sharp"])) < 6.5
    assert np.median(np.abs(v["downup"] - v["sharp"])) < 6.5


def test_any_size_maps_back_to_the_original(calib, crops):
    img, cam = crops[0]
    big = cv2.resize(img, (img.shape[1] * 3, img.shape[0] * 3), interpolation=cv2.INTER_CUBIC)
    a, b = calib.calibrate(img, refine=False), calib.calibrate(big, refine=False)
    assert (b.width, b.height) == (big.shape[1], big.shape[0])
    assert abs(a.vfov_deg - b.vfov_deg) < 1.0 and abs(a.pitch_deg - b.pitch_deg) < 1.0
    # The fusion sees more detail in the larger file but detects lines at one resolution; where
    # its segments differ, so can the model of the lines the evidence picks, and a focal length
    # the lines measure follows them. Over several crops the answers still agree within the
    # stated sigma of their difference for most, and within 3 sigma for all (measured on these
    # 6: vFoV 0-11 deg apart within 1.1 sigma, and one crop where a Manhattan pair won in one
    # size and free azimuths in the other, 24 deg apart, 2.5 sigma).
    within = []
    for small, _ in crops[:6]:
        large = cv2.resize(
            small, (small.shape[1] * 3, small.shape[0] * 3), interpolation=cv2.INTER_CUBIC
        )
        ra, rb = calib.calibrate(small), calib.calibrate(large)
        for k in ("vfov", "pitch"):
            z = abs(getattr(ra, k) - getattr(rb, k)) / math.hypot(
                getattr(ra, f"{k}_std"), getattr(rb, f"{k}_std")
            )
            assert z < 3
            within.append(z < 1.1)
    assert sum(within) >= 9
    assert b.focal_px == pytest.approx(3 * a.focal_px, rel=0.05)
    (_, yl), (_, yr) = b.horizon_endpoints()
    (_, al), (_, ar) = a.horizon_endpoints()
    assert yl == pytest.approx(3 * al, abs=0.05 * big.shape[0])


def test_known_field_of_view_constrains_pitch(calib, crops):
    img, cam = crops[1]
    est = calib.calibrate(img, vfov=cam.vfov)
    assert est.vfov == pytest.approx(cam.vfov, abs=1e-3) and est.vfov_source == "given"
    assert est.vfov_std == 0.0
    with pytest.raises(ValueError, match="impossible"):
        calib.calibrate(img, vfov=4.0)


def test_saturated_horizon_is_low_confidence_not_a_wrong_pitch(calib):
    bins = default_bins()
    n = bins["rho"].n
    probs = {
        "psi": bins["psi"].encode([0.0]),
        "vfov": bins["vfov"].encode([0.5]),
        "rho": np.zeros((1, n)),
    }
    probs["rho"][0, -1] = 1.0  # all mass in the last offset bin: horizon far above the image
    est = calib._estimate(probs, LoadedImage(np.zeros((300, 400, 3), np.uint8), 400, 300))
    assert est.pitch is None and est.horizon_offset is None
    assert any("far down" in w for w in est.warnings)
    js = est.to_json()
    assert js["pitch_deg"] is None and js["warnings"] and "warning" not in js
    assert pitch_to_rho(math.radians(-45), 0.5) > 1.6  # such a camera exists


def test_bad_inputs(calib, tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        calib.calibrate(tmp_path / "missing.jpg")
    with pytest.raises(ValueError, match="uint8"):
        calib.calibrate(np.zeros((10, 10), np.float32))
    with pytest.raises(ValueError, match="no such checkpoint"):
        Calibrator.load(tmp_path / "none.safetensors")


def test_mirror_averaging_makes_a_mirrored_photo_the_mirrored_camera(calib, crops):
    img, _ = crops[2]
    mirrored = np.ascontiguousarray(img[:, ::-1])
    exact = Calibrator.load(backend="torch", refine=False)  # the float networks
    a, b = exact.calibrate(img), exact.calibrate(mirrored)
    # Equal up to resampling: a mirrored image resizes onto a slightly shifted pixel grid.
    assert b.roll == pytest.approx(-a.roll, abs=1e-3)
    assert b.vfov == pytest.approx(a.vfov, abs=1e-3) and b.pitch == pytest.approx(a.pitch, abs=1e-3)
    # At the network's own resolution the grid is the same both ways, and the mirror exact on
    # the int8 default too; without mirror averaging the network alone is not symmetric (in
    # roll, pitch or vFoV: which one shows it on a given crop depends on the weights).
    small = cv2.resize(img, (64, 48), interpolation=cv2.INTER_AREA)
    flipped = np.ascontiguousarray(small[:, ::-1])
    asymmetry = []
    for c in (calib, Calibrator.load(flip_tta=False, refine=False)):
        a, b = c.calibrate(small, refine=False), c.calibrate(flipped, refine=False)
        asymmetry.append(max(abs(b.roll + a.roll), abs(b.pitch - a.pitch), abs(b.vfov - a.vfov)))
    assert asymmetry[0] < 1e-9 and asymmetry[1] > 2e-3, asymmetry


def test_steep_cameras_get_a_low_confidence_warning(calib):
    """The network never saw cameras pitched far down: it must not answer silently."""
    from photocal.colour import display_encode
    from photocal.eval.steep import flagged as is_flagged
    from photocal.panorama import crop_from_panorama, load_panorama

    pano = load_panorama(FIXTURE)
    flagged = 0
    for yaw in range(0, 360, 60):
        cam = Camera.from_vfov(320, 240, math.radians(40), math.radians(-70), 0.0)
        img = (
            np.clip(display_encode(crop_from_panorama(pano, cam, math.radians(yaw)) * 0.6), 0, 1)
            * 255
        ).astype(np.uint8)
        est = calib.calibrate(img, refine=False)
        flagged += is_flagged(est)
    assert flagged >= 4  # measured: 5 of 6


def test_the_low_confidence_threshold_comes_from_the_checkpoint(calib, crops):
    img, _ = crops[0]

    def warned(threshold_deg):
        info = {**calib.info, "low_confidence_pitch_std_deg": threshold_deg}
        c = Calibrator(calib.net, calib.bins, calib.preprocess, info, refine=False)
        return any("low confidence" in w for w in c.calibrate(img).warnings)

    sigma = math.degrees(calib.calibrate(img, refine=False).pitch_std)
    assert warned(sigma * 0.9) and not warned(sigma * 1.1)


def test_an_estimate_is_a_value(calib):
    import dataclasses

    est = calib.calibrate(np.full((240, 320, 3), 128, np.uint8), refine=False)
    with pytest.raises(dataclasses.FrozenInstanceError):
        est.vfov = 1.0
    wider = est.replace(vfov=est.vfov * 1.2)
    assert wider is not est and wider.vfov > est.vfov and est.focal_px > wider.focal_px
    assert est.warned("x").warnings == (*est.warnings, "x") and "x" not in est.warnings
    cam = est.camera
    assert cam.focal_px == est.focal_px and cam.horizon_offset == est.horizon_offset


def test_a_16_bit_grey_photo_is_the_same_photo_in_8_bits(calib, tmp_path):
    from PIL import Image

    from photocal.calibrator import example_photo_path

    grey = np.asarray(Image.open(example_photo_path()).convert("L")).astype(np.uint16)
    Image.fromarray(grey * 257).save(tmp_path / "g16.png")  # mode I;16
    Image.fromarray(grey.astype(np.uint8)).save(tmp_path / "g8.png")
    assert Image.open(tmp_path / "g16.png").mode.startswith("I")
    a, b = (calib.calibrate(tmp_path / n, refine=False) for n in ("g16.png", "g8.png"))
    assert (a.vfov, a.pitch, a.roll) == pytest.approx((b.vfov, b.pitch, b.roll), abs=1e-6)


def test_the_network_alone_reads_a_file_alike_however_it_is_asked(calib):
    from photocal.calibrator import example_photo_path

    alone = Calibrator.load(refine=False).calibrate(example_photo_path())
    per_call = calib.calibrate(example_photo_path(), refine=False)
    assert (per_call.vfov, per_call.pitch, per_call.roll) == (alone.vfov, alone.pitch, alone.roll)
