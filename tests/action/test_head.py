"""The learned action head: calibrated probabilities and coverage (no torch: features are given)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("sklearn")

from v2c_data.action.head import ActionHead  # noqa: E402


def _clusters(rng, centres: dict[str, np.ndarray], per_class: int, noise: float = 0.3):
    x, y = [], []
    for name, centre in centres.items():
        x.append(centre + noise * rng.standard_normal((per_class, len(centre))))
        y += [name] * per_class
    return np.concatenate(x), y


def test_a_clip_unlike_every_reviewed_one_gets_a_low_coverage_and_so_a_low_confidence():
    rng = np.random.default_rng(0)
    centres = {"push": np.array([3.0, 0, 0, 0]), "pull": np.array([-3.0, 0, 0, 0]), "put": np.array([0, 3.0, 0, 0])}
    x, y = _clusters(rng, centres, 8)
    head, report = ActionHead.fit(x, y, folds=4, seed=0)
    assert report["cv_accuracy"] == 1.0 and report["temperature"] > 0 and report["coverage_reference_distance"] > 0
    seen, _ = _clusters(rng, centres, 2)
    unseen = np.array([[0, -5.0, 0, 0], [0, -5.2, 0.1, 0]])  # "pick": no reviewed clip looks like it
    coverage = head.coverage(np.concatenate([seen, unseen]))
    assert coverage[:6].min() > 0.5 and coverage[6:].max() < 0.2, coverage
    ranked = head.predict(seen)
    assert [r[0][0] for r in ranked] == [a for a in centres for _ in range(2)]
    assert all(abs(sum(s for _, s in r) - 1) < 1e-6 for r in ranked)


def test_the_temperature_makes_cross_validated_probabilities_sharper_when_the_classes_separate():
    rng = np.random.default_rng(1)
    x, y = _clusters(rng, {"push": np.array([4.0, 0]), "pull": np.array([-4.0, 0])}, 10)
    head, report = ActionHead.fit(x, y, folds=5, seed=0)
    assert report["temperature"] <= 1.0
    assert head.predict(x[:1])[0][0][1] > 0.9
