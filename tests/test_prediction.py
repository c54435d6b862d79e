"""The prediction score: the model before an action foresees it, or not."""

import math

import numpy as np
import pytest
from taskpref.services.core import Task, TaskModel
from taskpref.services.core.prediction import running_hit_rate, score_prediction

TASK = Task.synthetic(4)


def test_a_uniform_model_cannot_choose_so_it_never_hits():
    model = TaskModel.from_prior(TASK)
    for observed in range(TASK.k):
        p = score_prediction(model, None, observed)
        assert not p.hit and p.predicted == 0
        assert p.log_loss == pytest.approx(math.log(TASK.k))
        assert p.observed_probability == pytest.approx(1 / TASK.k)


def test_the_row_of_the_previous_action_predicts():
    model = TaskModel.from_prior(TASK)
    model.transitions[1] = [1.0, 1.0, 7.0, 1.0]  # after 1: 2 with 0.7
    model.start[:] = [5.0, 3.0, 1.0, 1.0]  # start: 0 with 0.5
    hit = score_prediction(model, 1, 2)
    assert (hit.hit, hit.predicted, hit.predicted_probability) == (True, 2, pytest.approx(0.7))
    assert hit.log_loss == pytest.approx(-math.log(0.7))
    miss = score_prediction(model, 1, 3)
    assert (miss.hit, miss.predicted) == (False, 2)
    assert miss.log_loss == pytest.approx(-math.log(0.1))
    assert score_prediction(model, None, 0).hit  # at a start: pi
    with pytest.raises(ValueError, match="observed action 4"):
        score_prediction(model, None, 4)


def test_the_running_hit_rate():
    assert running_hit_rate([False, True, True, False]) == [0.0, 0.5, 2 / 3, 0.5]
    assert running_hit_rate([]) == []
    np.testing.assert_allclose(running_hit_rate([True] * 3), 1.0)
