import numpy as np
import pytest

from photocal.metrics import angle_errors, recall_auc, summarise_errors


def test_auc_of_known_error_sets():
    assert recall_auc([0.0] * 10) == pytest.approx([100.0, 100.0, 100.0])
    assert recall_auc([100.0] * 10) == pytest.approx([0.0, 0.0, 0.0])
    # Uniform errors on [0, 10]: recall(e) = e / 10, AUC up to t is t / 20.
    e = np.linspace(0, 10, 100001)
    assert recall_auc(e, (1.0, 5.0, 10.0)) == pytest.approx([5.0, 25.0, 50.0], abs=0.01)
    # One error of 2 deg among two samples, one failure: recall 0.5 from 0 (the exact 0), 1 never.
    assert recall_auc([0.0, np.inf], (10.0,)) == pytest.approx([50.0])


def test_failures_count_as_infinite_errors():
    e = angle_errors([1.0, None, float("nan"), -2.0], [0.0, 5.0, 5.0, 1.0])
    assert list(e[[0, 3]]) == [1.0, 3.0] and np.isinf(e[1]) and np.isinf(e[2])
    s = summarise_errors(e)
    assert s["failures"] == 2 and s["median"] == pytest.approx(2.0) and s["n"] == 4
