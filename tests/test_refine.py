import json
import math

import numpy as np
import pytest
from manhattan import manhattan_image

from photocal.bins import default_bins
from photocal.camera import Camera, pitch_to_rho
from photocal.cli import main
from photocal.imageio import write_image
from photocal.refine import Belief, refine_camera

rad = np.radians


def coarse(roll, pitch, vfov, sd=(2, 4, 8)):
    """A Gaussian belief as wrong as the network on unseen scenes, and its centre (radians)."""
    centre = rad([roll, pitch, vfov])
    return Belief.gaussian(*centre, *rad(sd)), centre


@pytest.mark.parametrize("vfov,pitch,roll", [(50, 5, -3), (70, -15, 10), (40, 20, 2)])
def test_manhattan_lines_pull_a_coarse_prior_to_the_truth(vfov, pitch, roll):
    cam = Camera.from_vfov(640, 480, *rad([vfov, pitch, roll]))
    img = manhattan_image(cam, seed=1, yaw_deg=35)
    # 3 deg roll, 5 deg pitch, 10 deg vFoV off.
    belief, start = coarse(roll + 3, pitch - 5, vfov + 10)
    r = refine_camera(img, belief, *start)
    assert r.model == "manhattan" and r.refined and r.inliers >= 80
    assert math.degrees(r.roll) == pytest.approx(roll, abs=0.3)
    assert math.degrees(r.pitch) == pytest.approx(pitch, abs=0.5)
    assert math.degrees(r.vfov) == pytest.approx(vfov, abs=1.5)
    assert r.focal_from_lines  # an orthogonal pair measures the focal length
    # Its own uncertainty is small where the lines are many, and positive.
    assert 0 < math.degrees(r.roll_std) < 1 and 0 < math.degrees(r.pitch_std) < 1.5
    assert 0 < math.degrees(r.vfov_std) < 3
    assert r.evidence["manhattan"] > max(r.evidence["network"], r.evidence.get("atlanta", -1e9))


def test_horizontal_lines_alone_give_the_horizon_and_the_focal_length():
    # No vertical line (a facade's courses, a shelf, a road's kerbs): the two orthogonal
    # horizontal vanishing points fix the horizon line and, through their orthogonality, the
    # focal length.
    cam = Camera.from_vfov(640, 480, *rad([55, 8, -4]))
    img = manhattan_image(cam, seed=1, yaw_deg=35, directions=(0, 2))
    belief, start = coarse(-1, 3, 65)
    r = refine_camera(img, belief, *start)
    assert r.model == "manhattan" and r.inliers >= 80
    assert math.degrees(r.roll) == pytest.approx(-4, abs=0.3)
    truth = pitch_to_rho(math.radians(8), math.radians(55))
    assert abs(pitch_to_rho(r.pitch, r.vfov) - truth) < 0.01
    assert math.degrees(r.vfov) == pytest.approx(55, abs=2)


def test_non_orthogonal_directions_are_atlanta_and_leave_the_focal_length_to_the_network():
    # Streets meeting at 60 deg: a Manhattan fit would bend the focal length to make them
    # orthogonal; the evidence picks the model with free azimuths, whose focal length is the
    # network's (up to what the vertical vanishing point says at this mild pitch).
    cam = Camera.from_vfov(640, 480, *rad([50, 3, 2]))
    img = manhattan_image(cam, seed=5, yaw_deg=20, between_deg=60)
    belief, start = coarse(0, 0, 50, sd=(2, 4, 4))
    r = refine_camera(img, belief, *start)
    assert r.model == "atlanta"
    assert math.degrees(r.roll) == pytest.approx(2, abs=0.3)
    assert math.degrees(r.vfov) == pytest.approx(50, abs=3)


@pytest.mark.parametrize("seed", [0, 1])
def test_lines_converging_above_a_camera_pitched_down_do_not_turn_it(seed):
    # One horizontal direction seen from a camera pitched 35 deg down: its lines converge to a
    # point above the frame, which the search first takes for the vertical one (a camera
    # turned by some 45 deg and pitched up); the fit from the network's own camera, with that
    # point as a horizontal direction, explains the same lines without turning it.
    cam = Camera.from_vfov(640, 480, *rad([50, -35, 2]))
    img = manhattan_image(cam, seed=seed, n=40, yaw_deg=60, directions=(0,))
    belief, start = coarse(0, -32, 55)
    r = refine_camera(img, belief, *start)
    assert r.refined and r.inliers >= 30
    assert math.degrees(r.roll) == pytest.approx(2, abs=2)
    assert math.degrees(r.pitch) == pytest.approx(-35, abs=5)  # was +35.6, roll -43


def _two_peaked_vfov(peaks_deg, width_deg=3.0):
    bins = default_bins()
    c = np.degrees(bins["vfov"].centers)
    p = sum(np.exp(-0.5 * ((c - m) / width_deg) ** 2) for m in peaks_deg)
    return bins, p / p.sum()


def test_a_two_peaked_belief_lets_the_lines_choose_the_peak():
    bins, p_vfov = _two_peaked_vfov((40, 70))
    cam = Camera.from_vfov(640, 480, *rad([70, -6, 3]))
    psi = np.exp(-0.5 * ((bins["psi"].centers - rad(1)) / rad(3)) ** 2)
    rho0 = pitch_to_rho(rad(-3), rad(55))
    rho = np.exp(-0.5 * ((bins["rho"].centers - rho0) / 0.15) ** 2)
    belief = Belief.from_distributions({"psi": psi, "rho": rho, "vfov": p_vfov}, bins)
    r = refine_camera(manhattan_image(cam, seed=2, yaw_deg=30), belief, *rad([1, -3, 55]))
    assert math.degrees(r.vfov) == pytest.approx(70, abs=2)
    # Without lines the belief stands: its expectation, between the peaks, is the network's.
    blank = refine_camera(np.full((480, 640, 3), 128, np.uint8), belief, *rad([1, -3, 55]))
    assert blank.model == "network" and math.degrees(blank.vfov) == pytest.approx(55)


@pytest.mark.parametrize("head,at_deg", [("vfov", 40.0), ("psi", 48.0), ("psi", 0.0)])
def test_the_belief_is_a_smooth_density_that_keeps_its_mass(head, at_deg):
    """The fusion's Laplace evidence reads the prior's curvature: it must not jump between bin
    centres (a log-density linear between them has zero curvature there and a kink at each,
    and rounding-level changes of the network's output then moved the fused camera), also
    where the roll bins widen (48 deg)."""
    bins = default_bins()
    c = bins[head].centers
    probs = {k: np.ones(len(bins[k].centers)) for k in ("psi", "rho", "vfov")}
    probs[head] = np.exp(-0.5 * ((c - rad(at_deg)) / rad(3)) ** 2) + 1e-4
    belief = Belief.from_distributions(probs, bins)
    density = belief.vfov if head == "vfov" else belief.roll
    i = int(np.argmin(np.abs(c - rad(at_deg))))
    step = float(c[i + 1] - c[i])
    x = c[i] + np.arange(-3 * step, 3 * step, step / 20)  # six bins about the peak
    f = np.array([density(v) for v in x])
    curvature = (f[2:] - 2 * f[1:-1] + f[:-2]) / (step / 20) ** 2
    assert np.abs(curvature).max() > 0  # a peak: curved
    assert np.abs(np.diff(curvature)).max() < 0.05 * np.abs(curvature).max()
    # no step anywhere: at each grid point, against the next representable number above it
    jumps = [abs(density(g) - density(float(np.nextafter(g, np.inf)))) for g in density.grid]
    assert max(jumps) < 1e-9
    lo, hi = bins[head].range
    grid = np.linspace(lo - 0.05, hi + 0.05, 40001)
    mass = np.exp([density(v) for v in grid]).sum() * (grid[1] - grid[0])
    assert mass == pytest.approx(1.0, abs=0.02)


@pytest.mark.parametrize("pitch_deg", [5.0, 60.0, 86.0])
def test_the_prior_is_its_kernels_summed_wherever_its_values_lie(pitch_deg):
    """The three densities evaluated together equal each one's kernels summed directly, also
    for an outside prior (an IMU's) whose horizon offset lies hundreds of half-heights away
    (a telephoto pointed steeply); far outside every kernel's reach, far below them."""
    belief = Belief.gaussian(*rad([1.0, pitch_deg, 10.0]), *rad([2.0, 3.0, 3.0]))
    rho0 = float(pitch_to_rho(rad(pitch_deg), rad(10.0)))

    def direct(density, x):
        centre, inv_width, log_amp = density._kernels
        terms = log_amp - 0.5 * ((x[:, None] - centre) * inv_width) ** 2
        top = terms.max(1)
        out = top + np.log(np.exp(terms - top[:, None]).sum(1))
        beyond = np.maximum(np.maximum(density.lo - x, x - density.hi), 0.0)
        return out - 0.5 * (beyond / density.tail) ** 2

    rng = np.random.default_rng(0)
    for density, mid, spread in (
        (belief.roll, rad(1.0), rad(10)),
        (belief.rho, rho0, 10 * belief.rho.tail),
        (belief.vfov, rad(10.0), rad(15)),
    ):
        x = mid + spread * np.r_[rng.normal(size=200), -40, -8, 8, 40]
        got, want = density(x), direct(density, x)
        near = want > -60  # beyond every kernel's reach the nearest one alone is summed
        assert near.sum() > 100 and not near.all()
        np.testing.assert_allclose(got[near], want[near], rtol=1e-9, atol=1e-9)
        assert np.all(got[~near] < -55)
    n = 50
    roll, pitch = (
        rad(1.0) + rad(5) * rng.normal(size=n),
        rad(pitch_deg) + rad(2) * rng.normal(size=n),
    )
    logf = np.log(1.0 / np.tan(rad(10.0) / 2)) + 0.1 * rng.normal(size=n)
    together = belief.log_prior(roll, pitch, logf, 1.0)
    one_by_one = [belief.log_prior(r, p, f, 1.0) for r, p, f in zip(roll, pitch, logf)]
    np.testing.assert_allclose(together, one_by_one, rtol=1e-12)
    # a scalar pitch and focal length with several rolls: one value per roll
    assert belief.log_prior(roll[:3], pitch[0], logf[0], 1.0).shape == (3,)


def test_a_sharp_belief_holds_the_lines_and_a_flat_one_lets_them_decide():
    cam = Camera.from_vfov(640, 480, *rad([60, 5, -2]))
    img = manhattan_image(cam, seed=3, yaw_deg=40, n=30)
    sharp = Belief.gaussian(*rad([-2, 5, 50]), *rad([2, 3, 0.5]))
    flat = Belief.gaussian(*rad([-2, 5, 50]), *rad([2, 3, 30]))
    held = refine_camera(img, sharp, *rad([-2, 5, 50]))
    free = refine_camera(img, flat, *rad([-2, 5, 50]))
    assert abs(math.degrees(held.vfov) - 50) < 2
    assert abs(math.degrees(free.vfov) - 60) < 2


def test_fixed_parameters_stay_and_improve_the_rest():
    cam = Camera.from_vfov(640, 480, *rad([55, 8, -4]))
    img = manhattan_image(cam, seed=2, yaw_deg=30)
    belief, _ = coarse(-1, 3, 55)
    r = refine_camera(img, belief, *rad([-1, 3, 55]), fix_vfov=True)
    assert math.degrees(r.vfov) == pytest.approx(55, abs=1e-9) and r.vfov_std == 0
    assert math.degrees(r.pitch) == pytest.approx(8, abs=0.5)
    belief, _ = coarse(-4, 8, 70)
    g = refine_camera(img, belief, *rad([-4, 8, 70]), fix_roll=True, fix_pitch=True)
    assert math.degrees(g.roll) == pytest.approx(-4, abs=1e-9)
    assert math.degrees(g.pitch) == pytest.approx(8, abs=1e-9)
    assert math.degrees(g.vfov) == pytest.approx(55, abs=2)  # the orthogonal pair's doing
    assert g.roll_std == 0 and g.pitch_std == 0


def test_without_lines_the_network_stands():
    rng = np.random.default_rng(0)
    belief, start = coarse(2, 3, 50, sd=(1, 2, 5))
    for img in (
        np.full((480, 640, 3), 128, np.uint8),
        rng.integers(0, 255, (480, 640, 3), dtype=np.uint8),
    ):
        r = refine_camera(img, belief, *start)
        assert not r.refined and r.model == "network" and r.inliers == 0 and r.reason
        assert (r.roll, r.pitch, r.vfov) == pytest.approx(tuple(start))


def test_calibrator_fuses_by_default_explains_and_takes_gravity(tmp_path, capsys):
    from photocal import Calibrator

    cam = Camera.from_vfov(640, 480, *rad([60, -10, 5]))
    img = manhattan_image(cam, seed=3, yaw_deg=40)
    calib = Calibrator.load()
    raw, ref = calib.calibrate(img, refine=False), calib.calibrate(img)
    assert ref.refined and not raw.refined
    assert ref.fusion["model"] == "manhattan" and ref.fusion["inliers"] >= 80
    assert raw.fusion == {"model": "network", "inliers": 0}
    assert abs(ref.pitch_deg + 10) < min(0.6, abs(raw.pitch_deg + 10) + 1e-9)
    assert abs(ref.roll_deg - 5) < 0.3 and abs(ref.vfov_deg - 60) < 2
    assert ref.vfov_source == "lines"
    given = calib.calibrate(img, roll=math.radians(5), pitch=math.radians(-10))
    assert given.roll_deg == pytest.approx(5) and given.pitch_deg == pytest.approx(-10)
    assert given.roll_std == 0 and given.pitch_std == 0
    assert abs(given.vfov_deg - 60) < 2

    path = tmp_path / "m.png"
    write_image(path, img)
    assert main(["calibrate", str(path), "--json", "--no-refine"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] is False and out["fusion"] == {"model": "network", "inliers": 0}
    assert out["vfov_source"] == "network"
    assert main(["calibrate", str(path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] is True and out["fusion"]["model"] == "manhattan"
    assert main(["calibrate", str(path), "--json", "--roll-deg", "5", "--pitch-deg", "-10"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] is True and out["roll_deg"] == 5 and out["pitch_deg"] == -10
    every = ["--json", "--roll-deg", "5", "--pitch-deg", "-10", "--vfov-deg", "60"]
    assert main(["calibrate", str(path), *every]) == 0  # nothing is left for the lines
    out = json.loads(capsys.readouterr().out)
    assert out["refined"] is False and out["fusion"] == {"model": "network", "inliers": 0}
    assert (out["vfov_deg"], out["pitch_deg"], out["roll_deg"]) == (60, -10, 5)
    assert main(["calibrate", str(path), "--pitch-deg", "95"]) == 2
    assert "--pitch-deg 95 is impossible" in capsys.readouterr().err


def test_each_model_reports_at_least_its_own_floor():
    # The calibrator widens the fusion's posterior by the floor fitted for the chosen model.
    from photocal import Calibrator

    calib = Calibrator.load()
    cam = Camera.from_vfov(640, 480, *rad([55, 6, -3]))
    est = calib.calibrate(manhattan_image(cam, seed=4, yaw_deg=30))
    floors = calib.std_floor.get(est.refined_by, calib.std_floor.get("refined", {}))
    assert est.refined_by == "manhattan"
    for k, floor in floors.items():
        assert math.degrees(getattr(est, f"{k}_std")) >= floor - 1e-9
    assert abs(est.roll_deg + 3) < 0.5


def test_an_uncertain_field_of_view_is_said_in_words(tmp_path, capsys):
    # A blank photo: no lines, and the network cannot see the field of view.
    from photocal import Calibrator

    est = Calibrator.load().calibrate(np.full((480, 640, 3), 128, np.uint8))
    assert math.degrees(est.vfov_std) > 10
    assert f"field of view uncertain: ±{math.degrees(est.vfov_std):.0f}°" in est.warnings
    path = tmp_path / "blank.png"
    write_image(path, np.full((480, 640, 3), 128, np.uint8))
    assert main(["calibrate", str(path)]) == 0
    said = capsys.readouterr()
    assert "(field of view uncertain: ±" in said.out
    assert "field of view uncertain" not in said.err  # said once, in the row
    # A line-rich photo whose lines measure the focal length says nothing of the kind.
    cam = Camera.from_vfov(640, 480, *rad([55, 6, -3]))
    sure = Calibrator.load().calibrate(manhattan_image(cam, seed=4, yaw_deg=30))
    assert not any(w.startswith("field of view uncertain") for w in sure.warnings)


@pytest.mark.parametrize("seed", [3, 4])
def test_lines_of_a_steep_view_put_the_horizon_beyond_the_range_unbent(seed):
    """The outermost horizon bins hold every offset beyond their range (a camera pitched far up
    or down), so their mass is spread beyond it: the lines of a steep view place the horizon
    there without the prior pulling it back (it fell off within a tenth of a half-height)."""
    bins = default_bins()
    cam = Camera.from_vfov(640, 480, *rad([50, 55, 2]))
    assert pitch_to_rho(rad(55), rad(50)) < bins["rho"].range[0]  # beyond the last bin
    psi = np.exp(-0.5 * ((bins["psi"].centers - rad(0)) / rad(4)) ** 2)
    vfov = np.exp(-0.5 * ((bins["vfov"].centers - rad(50)) / rad(8)) ** 2)
    rho = np.exp(-0.5 * ((bins["rho"].centers - pitch_to_rho(rad(20), rad(50))) / 0.1) ** 2)
    rho = 0.6 * rho / rho.sum()
    rho[0] += 0.4  # "beyond", on the side of a camera pitched up
    belief = Belief.from_distributions({"psi": psi, "rho": rho, "vfov": vfov}, bins)
    r = refine_camera(manhattan_image(cam, seed=seed, n=20, yaw_deg=30), belief, *rad([0, 20, 50]))
    assert r.model == "manhattan" and math.degrees(r.pitch) == pytest.approx(55, abs=0.5)
