"""What the dashboard computes from the messages: its pure readings."""

import argparse

import numpy as np
import pytest
from taskpref.services.core.model import TaskModel
from taskpref.services.dashboard import main as dashboard_main
from taskpref.services.dashboard.readings import (
    ChainRule,
    chain_edges,
    expected_kl_bits,
    kl_from_truth,
    top_questions,
)


def test_kl_from_truth_is_the_models_kl_on_the_published_means():
    rng = np.random.default_rng(1)
    truth = TaskModel(rng.uniform(0.5, 5, 4), rng.uniform(0.5, 5, (4, 4)))
    model = TaskModel(rng.uniform(0.5, 5, 4), rng.uniform(0.5, 5, (4, 4)))
    kl = kl_from_truth(truth, model.start_mean, model.transition_mean)
    assert kl == pytest.approx(model.kl_from(truth), rel=1e-12) and kl > 0
    assert kl_from_truth(truth, truth.start_mean, truth.transition_mean) == pytest.approx(0.0)


def test_expected_kl_is_the_mean_kl_of_draws_from_the_dirichlet():
    rng = np.random.default_rng(0)
    for alpha in (np.ones(9), np.array([12.0, 1, 1, 3, 1]), np.array([0.5, 0.7, 40.0])):
        theta = rng.dirichlet(alpha, size=400_000)
        mean = alpha / alpha.sum()
        sampled = np.mean(np.sum(theta * np.log2(theta / mean), axis=1))
        assert expected_kl_bits(alpha) == pytest.approx(sampled, rel=0.01)
    rows = np.array([np.ones(9), np.r_[1000.0, np.ones(8)]])
    bits = expected_kl_bits(rows)
    assert bits.shape == (2,) and bits[1] < bits[0] / 20  # evidence makes it fall


def test_the_adaptive_chain_draws_the_likeliest_above_the_floor():
    start = np.array([0.6, 0.1, 0.1, 0.2])
    matrix = np.array([[0.25, 0.25, 0.25, 0.25],   # the prior: nothing to draw
                       [0.1, 0.1, 0.5, 0.3],       # two
                       [0.1, 0.1, 0.7, 0.1],       # one: the others sit on the floor
                       [0.4, 0.1, 0.3, 0.2]])      # the end's row is skipped
    edges = chain_edges(start, matrix, ChainRule(), skip_rows=[3])
    assert edges == [(None, 0, 0.6), (1, 2, 0.5), (1, 3, 0.3), (2, 2, 0.7)]
    # at least half of the row's best: 0.2 < 0.6 / 2 for pi
    fixed = chain_edges(start, matrix, ChainRule(threshold=0.3), skip_rows=[3])
    assert fixed == [(None, 0, 0.6), (1, 2, 0.5), (1, 3, 0.3), (2, 2, 0.7)]
    assert chain_edges(start, matrix, ChainRule(top=1))[1:] == [(1, 2, 0.5), (2, 2, 0.7),
                                                               (3, 0, 0.4)]
    with pytest.raises(ValueError, match="chain threshold"):
        ChainRule(threshold=0.0)
    with pytest.raises(ValueError, match="at least 1"):
        ChainRule(top=0)


def test_the_chain_rule_comes_from_the_command_line():
    parser = argparse.ArgumentParser()
    dashboard_main.add_arguments(parser)
    assert dashboard_main.chain_rule(parser.parse_args([])) == ChainRule(top=2)
    rule = dashboard_main.chain_rule(parser.parse_args(["--chain-threshold", "0.2"]))
    assert rule.threshold == 0.2 and "0.2" in rule.describe()
    with pytest.raises(ValueError, match="chain threshold must be in"):
        dashboard_main.chain_rule(parser.parse_args(["--chain-threshold", "2"]))


def test_the_top_questions_keep_the_asked_one():
    pool = [("a", -0.1), ("b", -0.5), ("c", -0.3), ("d", 0.0)]
    assert top_questions(pool, "c", 2) == [(1, "b", -0.5), (2, "c", -0.3)]
    assert top_questions(pool, "d", 2) == [(1, "b", -0.5), (2, "c", -0.3), (4, "d", 0.0)]
    assert top_questions(pool, None, 9) == [(1, "b", -0.5), (2, "c", -0.3), (3, "a", -0.1),
                                            (4, "d", 0.0)]
