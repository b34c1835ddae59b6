import json

import numpy as np
import pytest

from photocal.cli import main
from photocal.perceptual import (
    fit_measure,
    perceptual_sensitivity,
    pitch_deg_for_rho_error,
    reconstructed_records,
)

T = (60.0, 0.0, 0.0)


def test_default_measure_meets_the_reported_tolerances():
    s = perceptual_sensitivity
    assert s(T, T) < 5
    assert s(T, (60, 0, 2)) < 25 and s(T, (60, 0, 12)) > 80 and s(T, (60, 0, -12)) > 80
    assert s(T, (60, pitch_deg_for_rho_error(0.1, 60), 0)) < 25
    assert s(T, (60, pitch_deg_for_rho_error(0.4, 60), 0)) > 60
    assert s(T, (20, 0, 0)) < 25  # 40 deg too narrow
    assert s(T, (90, 0, 0)) > 60  # 30 deg too wide
    # More room for roll errors when the roll itself is large.
    assert s((60, 0, 25), (60, 0, 31)) < s(T, (60, 0, 6))


def test_knn_reproduces_hand_built_study_records():
    """Clusters of records with known shares: the measure returns each cluster's sensitivity."""
    rng = np.random.default_rng(1)
    records = []
    clusters = [
        ((50, 0, 0), (50, 0, 10), 1.0),
        ((50, 0, 0), (50, 0, 1), 0.5),
        ((70, 10, 5), (40, 10, 5), 0.75),
    ]
    for truth, est, share in clusters:
        for _ in range(20):
            jitter = rng.normal(0, 0.05, 3)
            records.append(
                {
                    "truth": list(np.add(truth, jitter)),
                    "estimate": list(np.add(est, jitter)),
                    "share": share,
                }
            )
    m = fit_measure(records)
    for truth, est, share in clusters:
        assert perceptual_sensitivity(truth, est, m) == pytest.approx((share - 0.5) * 200)
    # Vectorised over many cameras at once.
    t = np.array([[50, 50], [0, 0], [0, 0]], float)
    e = np.array([[50, 50], [0, 0], [10, 1]], float)
    assert perceptual_sensitivity(t, e, m) == pytest.approx([100.0, 0.0])


def test_reconstructed_records_look_like_the_study():
    recs = reconstructed_records(2000, seed=3)
    shares = np.array([r["share"] for r in recs])
    assert shares.min() >= 0.5 and shares.max() <= 1.0
    assert 0.2 < (shares > 0.95).mean() < 0.9  # many obvious, many unnoticed
    with pytest.raises(ValueError, match="at least 15"):
        fit_measure(recs[:10])


def test_cli_prints_json(capsys):
    assert main(["perceptual", "--truth", "60,0,0", "--estimate", "60,0,12"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["sensitivity"] > 80 and "reconstructed" in out["measure"]
    assert main(["perceptual", "--truth", "200,0,0", "--estimate", "60,0,0"]) == 2  # a bad flag
    err = capsys.readouterr().err
    assert err.startswith("photocal perceptual: error: --truth 200,0,0 (VFOV,PITCH,ROLL):")
    assert "strictly between 0 and 180" in err and len(err.splitlines()) == 1
    assert main(["perceptual", "--truth", "60,0,0", "--estimate", "60,95,0"]) == 2
    assert "--estimate 60,95,0 (VFOV,PITCH,ROLL): the pitch must" in capsys.readouterr().err
    assert main(["perceptual", "--truth", "60,10,0", "--estimate", "60,10,360"]) == 2
    assert "the roll must lie strictly between -90 and 90" in capsys.readouterr().err


def test_a_mirror_image_is_judged_alike():
    # A mirror negates roll and its error; the measure must not tell the two apart, for the
    # shipped measure and for one fitted to records that are not symmetric themselves.
    rng = np.random.default_rng(4)
    truth = np.stack([rng.uniform(30, 90, 50), rng.uniform(-20, 20, 50), rng.uniform(-20, 20, 50)])
    est = truth + rng.normal(0, [[8], [4], [5]], (3, 50))
    mirror = np.array([[1], [1], [-1]])
    lopsided = [r for r in reconstructed_records(3000, seed=5) if r["estimate"][2] > r["truth"][2]]
    for m in (None, fit_measure(lopsided)):
        a = perceptual_sensitivity(truth, est, m)
        assert np.allclose(a, perceptual_sensitivity(truth * mirror, est * mirror, m))
        assert a.std() > 5  # not one value for everything
