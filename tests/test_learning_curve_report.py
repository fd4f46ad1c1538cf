"""The learning curve's report: feedback arms compared with the ablation episode by episode."""

from __future__ import annotations

import numpy as np
import pytest

from bench.learning_curve import paired, plot, point, table


def _curve(success: list[list[float]], shift: float = 0.0) -> list[dict]:
    points = []
    for step, values in enumerate(success):
        per = {"coverage": [0.5 + shift] * len(values), "iou": [0.4] * len(values), "success": values}
        scores = {"per_episode": {"coverage": per["coverage"], "iou": per["iou"], "success": [v > 0 for v in values]}}
        points.append({**point(scores, feedback=50 * step, version=step + 1, seconds=1.0, seed=step),
                       "published": True, "current": step + 1})
    return points


def test_paired_differences_see_what_unpaired_intervals_cannot(tmp_path):
    rng = np.random.default_rng(0)
    episodes = 40
    hard = rng.random(episodes) < 0.5  # the same seeds are hard for every arm
    ablation = [[float(not h and rng.random() < 0.6) for h in hard] for _ in range(2)]
    # feedback folds the same episodes as the ablation, and 6 more of the 40
    better = [list(a) for a in ablation]
    gained = [i for i, v in enumerate(better[1]) if v == 0][:6]
    for i in gained:
        better[1][i] = 1.0
    feedback, baseline = _curve(better, shift=0.05), _curve(ablation)
    rows = paired(feedback, baseline)
    assert [row["feedback"] for row in rows] == [0, 50]
    mean, low, high = rows[1]["success"]
    assert mean == pytest.approx(6 / 40) and low > 0  # the paired interval excludes 0 ...
    _, unpaired_low, _ = feedback[1]["success"]
    _, _, baseline_high = baseline[1]["success"]
    assert unpaired_low < baseline_high  # ... where the two arms' own intervals overlap
    assert rows[0]["success"] == (0.0, 0.0, 0.0) and rows[1]["coverage"][0] == pytest.approx(0.05)
    curves = {"quick": feedback, "ablation": baseline}
    assert "paired, per evaluation episode: arm - ablation" in table(curves)
    plot(curves, tmp_path / "curve.png")
    assert (tmp_path / "curve.png").stat().st_size > 10_000


def test_arms_evaluated_on_different_episodes_are_not_paired():
    with pytest.raises(ValueError, match="cannot be paired"):
        paired(_curve([[1.0, 0.0]]), _curve([[1.0, 0.0, 1.0]]))
