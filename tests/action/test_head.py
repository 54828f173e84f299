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


def _prediction(path: list[tuple[float, float]], widths: list[float] | None = None) -> dict:
    """A base-run row whose selected object track follows ``path`` (box centres, px; frame 240 px high)."""
    widths = widths or [34.0] * len(path)
    boxes = [[x - w / 2, y - 13, x + w / 2, y + 13] for (x, y), w in zip(path, widths, strict=True)]
    track = {"track_id": 1, "frame_index": list(range(len(path))), "xyxy": boxes}
    return {"height": 240, "num_frames": len(path), "tracks": [track], "object_selection": {"track_id": 1},
            "target_selection": None}


def _line(start, end, n=30, arc=0.0):
    t = np.linspace(0, 1, n)
    x = start[0] + (end[0] - start[0]) * t
    y = start[1] + (end[1] - start[1]) * t - arc * np.sin(np.pi * t)
    return list(zip(x.tolist(), y.tolist(), strict=True))


def test_the_trajectory_prior_reads_the_objects_path():
    from v2c_data.action.head import trajectory_prior
    from v2c_data.schema import PRIMITIVES

    def top(prediction):
        return PRIMITIVES[int(np.argmax(trajectory_prior(prediction)))]

    assert top({"height": 240, "tracks": [], "object_selection": None}) == "touch"  # nothing moved
    assert top(_prediction(_line((200, 150), (200, 80)))) == "pick"  # lifted and kept up
    assert top(_prediction(_line((200, 60), (200, 150)))) == "drop"  # fell
    assert top(_prediction(_line((200, 150), (120, 150)))) in ("push", "pull")  # slid along the table
    carried = _line((200, 150), (80, 115), arc=50)
    assert top(_prediction(carried)) in ("put", "move")  # carried over to somewhere else
    tilted = [34.0] * 15 + [24.0] * 15
    assert top(_prediction(carried, tilted)) == "pour"  # carried and turned on its side
    p = trajectory_prior(_prediction(carried))
    assert abs(p.sum() - 1) < 1e-9 and p.min() > 0  # every action keeps some probability


def test_with_the_prior_an_action_nobody_reviewed_is_proposed_from_the_path_and_the_head_decides_the_rest():
    from v2c_data.action.head import trajectory_prior
    from v2c_data.schema import PRIMITIVES

    rng = np.random.default_rng(0)
    # reviewed: pushes (slide left) and pulls (slide right) and puts (carried); nobody reviewed a pick
    rows, actions = [], []
    for action, path in (("push", lambda: _line((200, 150), (120 + rng.normal(0, 3), 150))),
                         ("pull", lambda: _line((200, 150), (280 + rng.normal(0, 3), 150))),
                         ("put", lambda: _line((200, 150), (80 + rng.normal(0, 3), 115), arc=50))):  # fmt: skip
        for _ in range(6):
            rows.append(_prediction(path()))
            actions.append(action)
    from v2c_data.action.head import trajectory_summary

    def features(predictions):
        summary = np.stack([trajectory_summary(p) for p in predictions])
        return summary + 0.01 * rng.standard_normal(summary.shape)

    x = features(rows)
    prior = np.stack([trajectory_prior(p) for p in rows])
    head, report = ActionHead.fit(x, actions, folds=3, seed=0, prior=prior)
    assert report["prior_power"] >= 0 and report["cv_accuracy"] >= 0.8
    new = [_prediction(_line((200, 150), (200, 80))), _prediction(_line((200, 150), (285, 150))),
           _prediction(_line((200, 150), (118, 150)))]  # a pick, a pull, a push  # fmt: skip
    new_prior = np.stack([trajectory_prior(p) for p in new])
    new_x = features(new)
    ranked = head.predict(new_x, new_prior)
    assert [r[0][0] for r in ranked] == ["pick", "pull", "push"], ranked
    assert {a for a, _ in ranked[0]} == set(PRIMITIVES)
    assert np.allclose(head.confidence(new_x, new_prior), [r[0][1] for r in ranked])
    # the same head without the prior cannot name the pick
    assert head.predict(new_x[:1])[0][0][0] != "pick"
