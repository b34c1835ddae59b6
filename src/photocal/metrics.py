"""Error measures for calibration estimates (degrees at this edge, as reports use them)."""

from __future__ import annotations

import numpy as np

__all__ = ["recall_auc", "angle_errors", "summarise_errors", "number_or_dash"]


def recall_auc(errors, thresholds=(1.0, 5.0, 10.0)) -> list[float]:
    """Area under the recall curve of absolute errors up to each threshold, in percent.

    The recall at error ``e`` is the share of samples with an error <= ``e``; failures count as
    infinite errors (pass ``inf``). Same definition as GeoCalib's and PixSfM's pose AUC.
    """
    e = np.sort(np.abs(np.asarray(errors, dtype=float)))
    n = len(e)
    if n == 0:
        return [float("nan")] * len(thresholds)
    recall = np.arange(1, n + 1) / n
    e = np.concatenate([[0.0], e])
    recall = np.concatenate([[0.0], recall])
    out = []
    for t in thresholds:
        last = np.searchsorted(e, t, side="left")
        x = np.concatenate([e[:last], [t]])
        y = np.concatenate([recall[:last], [recall[last - 1]]])
        out.append(float(np.trapezoid(y, x) / t * 100.0))
    return out


def angle_errors(pred_deg, true_deg) -> np.ndarray:
    """Absolute differences in degrees; ``None``/NaN predictions are failures (``inf``)."""
    p = np.array([np.nan if v is None else v for v in pred_deg], dtype=float)
    e = np.abs(p - np.asarray(true_deg, dtype=float))
    return np.where(np.isfinite(e), e, np.inf)


def summarise_errors(errors) -> dict:
    """Mean and median over successes, failure count, and AUC at 1/5/10 degrees over all."""
    e = np.asarray(errors, dtype=float)
    ok = e[np.isfinite(e)]
    return {
        "n": int(len(e)),
        "failures": int(len(e) - len(ok)),
        "mean": float(ok.mean()) if len(ok) else None,
        "median": float(np.median(ok)) if len(ok) else None,
        "auc": [round(a, 2) for a in recall_auc(e)],
    }


def number_or_dash(value: float | None, digits: int = 2, dash: str = "–") -> str:
    """A figure for a table: ``value`` to ``digits`` decimals, or ``dash`` where there is none.

    >>> number_or_dash(1.2345), number_or_dash(None), number_or_dash(7.0, 0, "-")
    ('1.23', '–', '7')
    """
    return dash if value is None else f"{value:.{digits}f}"
