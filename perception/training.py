"""Refitting the gap and dispersion modules' linear SVMs on labelled frames (scikit-learn's
soft-margin ``LinearSVC``), and reading / writing the boundaries with their provenance."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from perception.image import PerceptionError
from perception.obstacles import LinearBoundary


def fit_boundary(x: np.ndarray, y: np.ndarray, c: float = 1.0, source: str = "") -> LinearBoundary:
    """A one-feature soft-margin linear SVM: obstacle when ``weight · x + bias > 0``.

    Args:
        x: (N,) feature values; y: (N,) bool labels (True = obstacle), both classes present.
        c: the soft margin's C (smaller: wider margin, more misclassification tolerated).
    """
    from sklearn.svm import LinearSVC

    x = np.asarray(x, float).reshape(-1, 1)
    y = np.asarray(y, bool)
    if y.all() or not y.any():
        raise PerceptionError(f"fitting a boundary needs frames with and without obstacles, got {int(y.sum())} of "
                              f"{len(y)} with")
    # Standardise so C means the same whatever the feature's units; map back afterwards.
    mu, sd = float(x.mean()), float(x.std()) or 1.0
    svm = LinearSVC(C=c, class_weight="balanced", loss="hinge", max_iter=100_000, dual=True)
    svm.fit((x - mu) / sd, y)
    w, b = float(svm.coef_[0, 0]) / sd, float(svm.intercept_[0]) - float(svm.coef_[0, 0]) * mu / sd
    return LinearBoundary(w, b, source)


def save_boundaries(path: Path, gap: LinearBoundary, dispersion: LinearBoundary, provenance: dict) -> None:
    """Write both boundaries and where they come from (datasets, frames, date, scores) as JSON."""
    doc = {"gap": gap.__dict__, "dispersion": dispersion.__dict__,
           "provenance": {"fitted_at": datetime.now(UTC).isoformat(timespec="seconds"), **provenance}}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))


def load_boundaries(path: Path) -> tuple[LinearBoundary, LinearBoundary]:
    """The (gap, dispersion) boundaries of a :func:`save_boundaries` file."""
    try:
        doc = json.loads(path.read_text())
        return (LinearBoundary(**{k: doc["gap"][k] for k in ("weight", "bias", "source")}),
                LinearBoundary(**{k: doc["dispersion"][k] for k in ("weight", "bias", "source")}))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise PerceptionError(f"{path}: not an obstacle boundaries file from `mapreview train-obstacles` ({exc})") \
            from None
