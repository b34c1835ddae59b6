import json
import math

import numpy as np
import pytest
from manhattan import manhattan_image

from photocal.camera import Camera, pitch_to_rho
from photocal.cli import main
from photocal.imageio import write_image
from photocal.refine import refine_camera

rad = np.radians


@pytest.mark.parametrize("vfov,pitch,roll", [(50, 5, -3), (70, -15, 10), (40, 20, 2)])
def test_lines_pull_a_coarse_prior_to_the_truth(vfov, pitch, roll):
    cam = Camera.from_vfov(640, 480, *rad([vfov, pitch, roll]))
    img = manhattan_image(cam, seed=1, yaw_deg=35)
    # A prior as wrong as the network on unseen scenes: 3 deg roll, 5 deg pitch, 10 deg vFoV.
    r = refine_camera(img, *rad([roll + 3, pitch - 5, vfov + 10]), *rad([2, 4, 8]))
    assert r.refined and r.n_vertical >= 30 and r.n_horizontal >= 30
    assert math.degrees(r.roll) == pytest.approx(roll, abs=0.3)
    assert math.degrees(r.pitch) == pytest.approx(pitch, abs=0.5)
    assert math.degrees(r.vfov) == pytest.approx(vfov, abs=2.5)
    # Its own uncertainty is small where the lines are many, and positive.
    assert 0 < math.degrees(r.roll_std) < 1 and 0 < math.degrees(r.pitch_std) < 1.5


@pytest.mark.parametrize("vfov,pitch,roll", [(50, 5, -3), (70, -15, 10), (40, 20, 2)])
def test_horizontal_lines_alone_give_the_horizon(vfov, pitch, roll):
    # No vertical line (a facade's courses, a shelf, a road's kerbs): the two horizontal
    # vanishing points still fix the horizon line, so roll and the horizon's offset come right;
    # the focal length, unobservable here, leans on the prior.
    cam = Camera.from_vfov(640, 480, *rad([vfov, pitch, roll]))
    img = manhattan_image(cam, seed=1, yaw_deg=35, directions=(0, 2))
    prior = rad([roll + 3, pitch - 5, vfov + 10])
    r = refine_camera(img, *prior, *rad([2, 4, 8]))
    assert r.refined and r.n_horizontal >= 100 and r.n_vertical <= 5
    assert math.degrees(r.roll) == pytest.approx(roll, abs=0.3)
    truth = pitch_to_rho(math.radians(pitch), math.radians(vfov))
    assert abs(pitch_to_rho(r.pitch, r.vfov) - truth) < 0.01
    assert abs(pitch_to_rho(prior[1], prior[2]) - truth) > 0.04  # the prior was well off


def test_fixed_parameters_stay_and_improve_the_rest():
    cam = Camera.from_vfov(640, 480, *rad([55, 8, -4]))
    img = manhattan_image(cam, seed=2, yaw_deg=30)
    r = refine_camera(img, *rad([-1, 3, 55]), *rad([2, 4, 8]), fix_vfov=True)
    assert math.degrees(r.vfov) == pytest.approx(55, abs=1e-3) and r.vfov_std == 0
    assert math.degrees(r.pitch) == pytest.approx(8, abs=0.5)
    g = refine_camera(img, *rad([-4, 8, 70]), *rad([2, 4, 8]), fix_roll=True, fix_pitch=True)
    assert math.degrees(g.roll) == pytest.approx(-4, abs=1e-3)
    assert math.degrees(g.pitch) == pytest.approx(8, abs=1e-3)
    assert math.degrees(g.vfov) == pytest.approx(55, abs=2.5)  # the horizontal lines' doing


def test_without_lines_the_network_stands():
    rng = np.random.default_rng(0)
    for img in (np.full((480, 640, 3), 128, np.uint8),
                rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)):
        r = refine_camera(img, *rad([2, 3, 50]), *rad([1, 2, 5]))
        assert not r.refined and r.reason
        assert (r.roll, r.pitch, r.vfov) == pytest.approx(tuple(rad([2, 3, 50])))


def test_calibrator_refines_by_default_and_takes_gravity(tmp_path, capsys):
    from photocal import Calibrator

    cam = Camera.from_vfov(640, 480, *rad([60, -10, 5]))
    img = manhattan_image(cam, seed=3, yaw_deg=40)
    calib = Calibrator.load()
    raw, ref = calib.calibrate(img, refine=False), calib.calibrate(img)
    assert ref.refined and not raw.refined
    assert abs(ref.pitch_deg + 10) < min(0.6, abs(raw.pitch_deg + 10) + 1e-9)
    assert abs(ref.roll_deg - 5) < 0.3
    given = calib.calibrate(img, roll=math.radians(5), pitch=math.radians(-10))
    assert given.roll_deg == pytest.approx(5) and given.pitch_deg == pytest.approx(-10)
    assert given.roll_std == 0 and given.pitch_std == 0
    assert abs(given.vfov_deg - 60) < 3

    path = tmp_path / "m.png"
    write_image(path, img)
    assert main(["calibrate", str(path), "--json", "--no-refine"]) == 0
    assert json.loads(capsys.readouterr().out)["refined"] is False
    assert main(["calibrate", str(path), "--json", "--roll-deg", "5", "--pitch-deg", "-10"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] is True and out["roll_deg"] == 5 and out["pitch_deg"] == -10
    assert main(["calibrate", str(path), "--pitch-deg", "95"]) == 2
    assert "--pitch-deg 95.0 is impossible" in capsys.readouterr().err


def test_each_kind_of_refinement_reports_its_own_floor():
    # The horizon line alone is looser than a vertical vanishing point: the shipped model's
    # metadata floors its sigma higher, and the calibrator applies the floor of the kind it used.
    from photocal import Calibrator

    calib = Calibrator.load()
    floors = calib.std_floor
    assert floors["refined_horizon"]["pitch"] > floors["refined"]["pitch"]
    cam = Camera.from_vfov(640, 480, *rad([55, 6, -3]))
    for directions, kind in (((0, 1, 2), "refined"), ((0, 2), "refined_horizon")):
        est = calib.calibrate(manhattan_image(cam, seed=4, yaw_deg=30, directions=directions))
        assert est.refined and est.refined_by == kind
        assert math.degrees(est.pitch_std) >= floors[kind]["pitch"] - 1e-9
        assert abs(est.roll_deg + 3) < 0.5  # either kind gets the roll from the lines
