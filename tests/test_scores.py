"""D4RL-style normalised scores."""

import numpy as np
import pytest

from torchrl_cplan.data.scores import (
    D4RL_MAZE2D_REFERENCE_SCORES,
    REFERENCE_SCORES,
    normalized_score,
    reference_scores,
    resolve_task,
)


def test_hand_values():
    assert normalized_score("hopper", -20.272305) == pytest.approx(0.0)
    assert normalized_score("halfcheetah", 12135.0) == pytest.approx(100.0)
    # walker2d: 100 * (2297 - 1.629008) / (4592.3 - 1.629008)
    assert normalized_score("walker2d", 2297.0) == pytest.approx(50.0005, abs=1e-3)
    np.testing.assert_allclose(
        normalized_score("hopper-medium", np.array([[3234.3], [1607.013848]])), [[100.0], [50.0]], atol=1e-5
    )


def test_names_and_ids():
    assert resolve_task("cplan/hopper/medium-expert-v0") == "hopper"
    assert resolve_task("walker2d-medium-replay") == "walker2d"
    assert resolve_task("cplan/pointmaze/medium-v0") == "pointmaze-medium"
    assert reference_scores("pointmaze-large") == REFERENCE_SCORES["pointmaze-large"]


def test_pointmaze_references_measured_here():
    for maze in ("umaze", "medium", "large"):
        lo, hi = REFERENCE_SCORES[f"pointmaze-{maze}"]
        assert 0 < lo < hi
        assert (lo, hi) != D4RL_MAZE2D_REFERENCE_SCORES[f"maze2d-{maze}-v1"]
    lo, hi = REFERENCE_SCORES["pointmaze-umaze"]
    assert normalized_score("pointmaze-umaze", hi) == pytest.approx(100.0)


def test_unknown_task():
    with pytest.raises(KeyError, match="no reference scores for task 'antmaze'"):
        normalized_score("antmaze", 1.0)
    with pytest.raises(KeyError):
        resolve_task("maze2d-umaze-v1")
