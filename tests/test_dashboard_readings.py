"""What the dashboard computes from the messages: its pure readings."""

import argparse

import numpy as np
import pytest
from taskpref.schemas.files import default_task_path, load_task
from taskpref.services.core import question_pool
from taskpref.services.dashboard import main as dashboard_main
from taskpref.services.dashboard.readings import (
    ChainRule,
    chain_edges,
    expected_kl_bits,
    parse_question_key,
    top_questions,
)
from taskpref.services.learner.service import question_key

TASK = load_task(default_task_path())


def test_every_pool_question_is_found_again_from_its_key():
    n = 0
    for previous in [None, *range(TASK.k)]:
        for current in range(TASK.k):
            for q in question_pool(TASK, previous, current):
                assert parse_question_key(TASK, question_key(TASK, q)) == q
                n += 1
    assert n > 500
    for bad in ("XYZ:bread>ham:always", "FFQ:bread>toast:always", "FFQ:bread>ham:often",
                "PDQ:bread>ham", "nonsense"):
        with pytest.raises(ValueError, match=f"question '{bad}' does not fit task 'sandwich'"):
            parse_question_key(TASK, bad)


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
