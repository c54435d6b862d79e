"""Learners P, A, R and T (method §6): when they ask, what answers do to the model, feedback."""

import math
from dataclasses import replace

import numpy as np
import pytest
from taskpref.services.core import dirichlet
from taskpref.services.core.exact_engine import ExactEngine
from taskpref.services.core.learner import Learner, LearnerOptions
from taskpref.services.core.model import TaskModel
from taskpref.services.core.prediction import score_prediction
from taskpref.services.core.questions import DONT_KNOW, Kind, Question, question_pool
from taskpref.services.core.selection import Criterion, score_pool
from taskpref.services.core.wording import (
    APOLOGY_LINE,
    EXPECTED_LINES,
    NO_QUESTION_LINES,
    SURPRISED_LINES,
)
from taskpref.services.sim.teachers import DeterministicTeacher

RECIPE = ("bread", "butter", "ham", "cheese", "serve")
# method §6, word for word (up to the final full stop).
PAPER_NO_QUESTION = {
    "I don't have questions on this step, please continue",
    "This passage is clear, please continue",
}
PAPER_APOLOGY = "I'm sorry that my question was not clear"


@pytest.fixture(scope="module")
def engine(task):
    return ExactEngine(task.memberships)


@pytest.fixture(scope="module")
def recipe(task):
    return [task.index(a) for a in RECIPE]


def make(task, engine, strategy="A", seed=0, **kw):
    return Learner(task, engine, strategy=strategy, rng=np.random.default_rng(seed), **kw)


def play(learner, actions):
    """Observe the actions; returns the turns (questions are left unanswered)."""
    return [learner.observe(a) for a in actions]


def test_passive_never_asks(task, engine, recipe):
    learner = make(task, engine, "P")
    for _ in range(3):
        learner.begin_demonstration()
        turns = play(learner, recipe)
        assert all(t.question is None and t.line is None for t in turns)
        assert learner.pending is None
    assert learner.questions_asked == 0
    assert learner.model.start[recipe[0]] == 1 + 3
    for a, b in zip(recipe, recipe[1:], strict=False):
        assert learner.model.transitions[a, b] == 1 + 3
    assert learner.model.transitions.sum() == 81 + 3 * (len(recipe) - 1)


def test_active_asks_once_after_every_non_end_action(task, engine, recipe):
    learner = make(task, engine, "A")
    previous = None
    for turn_n, action in enumerate(recipe):
        turn = learner.observe(action)
        if task.is_end(action):
            assert turn.question is None and learner.pending is None
        else:
            assert turn.question is not None
            assert turn.question in question_pool(task, previous, action)
            assert learner.pending == turn.question
            assert turn.score == turn.best_score == pytest.approx(turn.scores.scores.min())
        assert learner.questions_asked == min(turn_n + 1, len(recipe) - 1)
        previous = action
    assert learner.questions_asked == len(recipe) - 1


def test_passive_update_happens_before_the_question(task, engine, recipe):
    # The paper's vocabulary, nothing left out of the pool.
    learner = make(task, engine, "A", options=LearnerOptions.watching())
    bread, butter = recipe[0], recipe[1]
    turn = learner.observe(bread)
    assert learner.model.start[bread] == 2.0
    # The pool was scored on the model that already holds the count.
    rescored = score_pool(learner.model, turn.scores.questions, engine, Criterion.ENTROPY)
    np.testing.assert_allclose(turn.scores.scores, rescored.scores, rtol=0, atol=1e-12)

    turn = learner.observe(butter)
    assert learner.model.transitions[bread, butter] == 2.0
    assert turn.scores.questions == question_pool(task, bread, butter)
    rescored = score_pool(learner.model, turn.scores.questions, engine, Criterion.ENTROPY)
    np.testing.assert_allclose(turn.scores.scores, rescored.scores, rtol=0, atol=1e-12)
    without = learner.model.copy()
    without.transitions[bread, butter] -= 1.0
    stale = score_pool(without, turn.scores.questions, engine, Criterion.ENTROPY)
    assert not np.allclose(turn.scores.scores, stale.scores)


def test_threshold_with_infinite_tau_asks_like_active(task, engine, recipe):
    active = make(task, engine, "A")
    threshold = make(task, engine, "T", tau=math.inf)
    for _ in range(2):
        for learner in (active, threshold):
            learner.begin_demonstration()
        for action in recipe:
            a, t = active.observe(action), threshold.observe(action)
            assert a.question == t.question
            assert t.line is None
            if a.question is not None:
                # The same answer keeps both models identical.
                active.answer(a.question, a.question.answers[1])
                threshold.answer(t.question, t.question.answers[1])
    assert threshold.questions_asked == active.questions_asked == 2 * (len(recipe) - 1)
    np.testing.assert_array_equal(active.model.transitions, threshold.model.transitions)


def test_threshold_with_minus_infinite_tau_never_asks(task, engine, recipe):
    learner = make(task, engine, "T", tau=-math.inf)
    lines = set()
    for action in recipe * 3:
        turn = learner.observe(action)
        assert turn.question is None and learner.pending is None
        if not task.is_end(action):
            assert turn.line in NO_QUESTION_LINES
            assert turn.line.rstrip(".") in PAPER_NO_QUESTION
            assert turn.best_score is not None and np.isfinite(turn.best_score)
            lines.add(turn.line)
    assert lines == set(NO_QUESTION_LINES), "both lines should be used"
    assert learner.questions_asked == 0
    passive = make(task, engine, "P")
    play(passive, recipe * 3)
    np.testing.assert_array_equal(learner.model.transitions, passive.model.transitions)


def test_threshold_asks_iff_best_score_at_most_tau(task, engine, recipe):
    active = make(task, engine, "A")
    best = active.observe(recipe[0]).best_score
    at = make(task, engine, "T", tau=best)
    turn = at.observe(recipe[0])
    assert turn.question is not None and turn.best_score == best
    below = make(task, engine, "T", tau=np.nextafter(best, -np.inf))
    turn = below.observe(recipe[0])
    assert turn.question is None and turn.best_score == best
    assert turn.line in NO_QUESTION_LINES


def test_random_asks_from_the_pool_reproducibly(task, engine, recipe):
    runs = []
    for seed in (7, 7, 8):
        learner = make(task, engine, "R", seed=seed)
        previous, asked = None, []
        for action in recipe:
            turn = learner.observe(action)
            if not task.is_end(action):
                assert turn.question in question_pool(task, previous, action,
                                                      learner.options.vocabulary)
            asked.append(turn.question)
            previous = action
        assert asked[-1] is None
        runs.append(asked)
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]
    firsts = {make(task, engine, "R", seed=s).observe(recipe[0]).question for s in range(20)}
    assert len(firsts) > 5, "R should not always pick the same question"


def _random_learner_asking(task, engine, action, want):
    """An R learner whose first question (after `action`) satisfies want(question)."""
    for seed in range(200):
        learner = make(task, engine, "R", seed=seed)
        turn = learner.observe(action)
        if want(turn.question):
            return learner, turn.question
    raise AssertionError("no seed found")


def _kept(learner, before, projected):
    """The row after an answer: the share answer_weight of the projection's shift."""
    return before + learner.options.answer_weight * (projected - before)


def test_answer_to_start_question_updates_pi_only(task, engine, recipe):
    for want in (lambda q: q.kind is Kind.SFQ, lambda q: q.kind is Kind.SDQ):
        learner, q = _random_learner_asking(task, engine, recipe[0], want)
        before = learner.model.copy()
        answer = q.answers[0]
        reply = learner.answer(q, answer)
        assert reply.updated and reply.answer == answer
        expected = _kept(learner, before.start, engine.update(before.start.copy(),
                                                              q.row_query(), answer))
        np.testing.assert_allclose(learner.model.start, expected, rtol=1e-12)
        assert not np.allclose(learner.model.start, before.start)
        np.testing.assert_array_equal(learner.model.transitions, before.transitions)


def test_answer_updates_only_the_touched_row(task, engine, recipe):
    learner = make(task, engine, "A")
    play(learner, recipe[:2])
    q = learner.pending
    assert q is not None and q.row is not None
    before = learner.model.copy()
    answer = "yes" if q.is_frequency else "first"
    reply = learner.answer(q, answer)
    assert reply.updated
    expected = _kept(learner, before.row(q.row), engine.update(before.row(q.row).copy(),
                                                               q.row_query(), answer))
    np.testing.assert_allclose(learner.model.transitions[q.row], expected, rtol=1e-12)
    assert not np.allclose(learner.model.transitions[q.row], before.transitions[q.row])
    others = [i for i in range(task.k) if i != q.row]
    np.testing.assert_array_equal(learner.model.transitions[others], before.transitions[others])
    np.testing.assert_array_equal(learner.model.start, before.start)


def test_dont_know_changes_nothing(task, engine, recipe):
    learner = make(task, engine, "A")
    play(learner, recipe[:3])
    q = learner.pending
    before = learner.model.copy()
    reply = learner.answer(q, DONT_KNOW)
    assert reply.line == APOLOGY_LINE
    assert reply.line.rstrip(".") == PAPER_APOLOGY
    assert reply.updated is False and reply.expected is None and reply.answer == DONT_KNOW
    np.testing.assert_array_equal(learner.model.start, before.start)
    np.testing.assert_array_equal(learner.model.transitions, before.transitions)
    assert learner.pending is None


@pytest.mark.parametrize("family", ["DQ", "FQ"])
def test_feedback_expected_iff_most_probable_answer(task, engine, recipe, family):
    def fresh():
        # alternate_families makes the second question an FQ (the first is a DQ here).
        learner = make(task, engine, "A", alternate_families=True)
        learner.observe(recipe[0])
        if family == "FQ":
            learner.answer(learner.pending, DONT_KNOW)
            learner.observe(recipe[1])
        return learner

    learner = fresh()
    q = learner.pending
    assert q.family == family
    evaluation = engine.evaluate(learner.model.row(q.row).copy(), [q.row_query()])[0]
    most_likely = evaluation.answers[int(np.argmax(evaluation.probability))]
    seen = set()
    for answer in q.answers[:-1]:
        learner = fresh()
        assert learner.pending == q
        reply = learner.answer(q, answer)
        assert reply.expected is (answer == most_likely)
        lines = EXPECTED_LINES if reply.expected else SURPRISED_LINES
        assert reply.line in lines
        seen.add(reply.expected)
    assert seen == {True, False}


def test_answering_a_question_that_is_not_pending_raises(task, engine, recipe):
    learner = make(task, engine, "A")
    never_asked = Question(Kind.FDQ, pre=recipe[0], choices=(7, 6))
    with pytest.raises(ValueError, match="pending"):
        learner.answer(never_asked, "either")
    turn = learner.observe(recipe[0])
    assert turn.question != never_asked
    with pytest.raises(ValueError, match="pending"):
        learner.answer(never_asked, "either")
    learner.answer(turn.question, turn.question.answers[0])
    with pytest.raises(ValueError, match="pending"):
        learner.answer(turn.question, turn.question.answers[0])  # already answered
    old = learner.observe(recipe[1]).question
    new = learner.observe(recipe[2]).question
    with pytest.raises(ValueError, match="pending"):
        learner.answer(old, old.answers[0])  # expired by the newer observe
    learner.answer(new, new.answers[0])
    learner.observe(recipe[3])
    learner.begin_demonstration()
    assert learner.pending is None


def test_answer_not_accepted_raises_naming_accepted_ones(task, engine, recipe):
    learner = make(task, engine, "A")
    q = learner.observe(recipe[0]).question
    bad = "no" if not q.is_frequency else "either"
    with pytest.raises(ValueError) as info:
        learner.answer(q, bad)
    message = str(info.value)
    for accepted in q.answers:
        assert accepted in message
    assert learner.pending == q, "a rejected answer must not discard the question"
    with pytest.raises(ValueError, match="maybe"):
        learner.answer(q, "maybe")


def test_alternate_families(task, engine, recipe):
    def families(alternate):
        learner = make(task, engine, "A", alternate_families=alternate)
        asked = []
        for _ in range(2):
            learner.begin_demonstration()
            for action in recipe:
                turn = learner.observe(action)
                if turn.question is not None:
                    asked.append(turn.question.family)
                    learner.answer(turn.question, turn.question.answers[0])
        return asked

    alternating = families(True)
    assert len(alternating) == 2 * (len(recipe) - 1)
    assert all(a != b for a, b in zip(alternating, alternating[1:], strict=False)), alternating
    plain = families(False)
    assert any(a == b for a, b in zip(plain, plain[1:], strict=False)), plain


def test_predict_next(task, engine, recipe):
    learner = make(task, engine, "P")
    best, p = learner.predict_next()
    np.testing.assert_allclose(p, 1 / task.k)
    for _ in range(3):
        learner.begin_demonstration()
        play(learner, recipe)
    best, p = learner.predict_next()  # after the end action: the first action
    assert best == recipe[0]
    assert p == pytest.approx(learner.model.start_mean.max())
    assert p == pytest.approx(4 / 12)
    for a, b in zip(recipe, recipe[1:], strict=False):
        learner.observe(a)
        best, p = learner.predict_next()
        row = learner.model.transition_mean[a]
        assert best == b == int(np.argmax(row))
        assert p == pytest.approx(row[b])


def test_mutual_information_criterion(task, engine, recipe):
    learner = make(task, engine, "A", criterion="mutual_information",
                   options=LearnerOptions.watching())
    entropy_learner = make(task, engine, "A", options=LearnerOptions.watching())
    previous = None
    for action in recipe[:2]:
        model = learner.model.copy()
        model.observe(previous, action)
        turn = learner.observe(action)
        pool = question_pool(task, previous, action)
        minus_info = np.empty(len(pool))
        for row in {q.row for q in pool}:
            idx = [n for n, q in enumerate(pool) if q.row == row]
            evaluations = engine.evaluate(
                model.row(row).copy(), [pool[n].row_query() for n in idx], fit=False
            )
            minus_info[idx] = [-e.mutual_information for e in evaluations]
        np.testing.assert_allclose(turn.scores.scores, minus_info, rtol=1e-9, atol=1e-12)
        assert turn.question == pool[int(np.argmin(minus_info))]
        assert turn.score == pytest.approx(minus_info.min(), abs=1e-12)
        assert np.all(minus_info <= 1e-12), "information is never negative"
        other = entropy_learner.observe(action)
        assert not np.allclose(turn.scores.scores, other.scores.scores)
        previous = action


def test_observe_rejects_unknown_action(task, engine):
    learner = make(task, engine, "A")
    for bad in (-1, task.k):
        with pytest.raises(ValueError, match=str(bad)):
            learner.observe(bad)


def test_bad_strategy_or_criterion(task, engine):
    with pytest.raises(ValueError):
        make(task, engine, "X")
    with pytest.raises(ValueError):
        make(task, engine, "A", criterion="entropyy")


# -- what makes each answer worth more (docs/learning.md) -----------------------------------


def answered_session(task, engine, recipe, options, demos=4, strategy="A", review=False):
    """A learner taught by an expert whose truth is the fixed recipe; returns it and its turns."""
    truth = TaskModel(np.ones(task.k), np.ones((task.k, task.k)))
    for _ in range(50):
        truth.observe_demonstration(recipe)
    teacher = DeterministicTeacher(truth, task.memberships)
    learner = make(task, engine, strategy, options=options)
    asked = []
    for _ in range(demos):
        learner.begin_demonstration()
        for action in recipe:
            turn = learner.observe(action)
            if turn.question is not None:
                asked.append((turn.question, tuple(learner.state().done)))
                learner.answer(turn.question, teacher.answer(turn.question))
        while review and (turn := learner.review()).question is not None:
            asked.append((turn.question, None))
            learner.answer(turn.question, teacher.answer(turn.question))
    return learner, asked


def test_default_learner_never_asks_the_same_question_twice(task, engine, recipe):
    _, asked = answered_session(task, engine, recipe, LearnerOptions(), review=True)
    questions = [q for q, _ in asked]
    assert len(questions) == len(set(questions)) > len(recipe)


def test_paper_learner_asks_again_what_was_answered(task, engine, recipe):
    _, asked = answered_session(task, engine, recipe, LearnerOptions.paper(), demos=12)
    questions = [q for q, _ in asked]
    assert len(set(questions)) < len(questions)


def test_no_question_names_an_action_already_done(task, engine, recipe):
    # The stacked recipe repeats bread, which the sandwich task marks repeatable.
    stacked = [task.index(a) for a in ("bread", "butter", "ham", "cheese", "bread", "serve")]
    for options, odd_allowed in ((LearnerOptions(), False), (LearnerOptions.paper(), True)):
        _, asked = answered_session(task, engine, stacked, options, demos=3)
        odd = 0
        for q, done in asked:
            earlier = {a for a in done[:-1] if not task.actions[a].repeatable}
            named = set(q.choices or ()) | ({q.post} if q.kind is Kind.FFQ else set())
            if q.kind is Kind.PDQ:
                named = {q.choices[1]}
            odd += bool(named & earlier)
        assert (odd > 0) == odd_allowed, options


def test_plausibility_floor_keeps_unlikely_actions_out(task, engine, recipe):
    learner, _ = answered_session(task, engine, recipe, LearnerOptions(plausibility_floor=0.3),
                                  demos=3)
    learner.begin_demonstration()
    turn = learner.observe(recipe[0])
    mean = learner.model.row(turn.question.row) / learner.model.row(turn.question.row).sum()
    q = turn.question
    named = list(q.choices[1:] if q.kind is Kind.SDQ else q.choices or ()) or (
        [q.post] if q.kind is Kind.FFQ else [])
    assert not named or mean[named].sum() >= 0.3


def test_answer_factors_are_refined_against_later_counts(task, engine, recipe):
    factors, _ = answered_session(task, engine, recipe, LearnerOptions(), demos=3)
    projected, _ = answered_session(task, engine, recipe,
                                    LearnerOptions(answer_model="project"), demos=3)
    assert all(f.site is not None for f in factors.state().answers)
    assert all(f.site is None for f in projected.state().answers)
    # The sites add up: prior + counts + every site is the model.
    counts = TaskModel.from_prior(task)
    for _ in range(3):
        counts.observe_demonstration(recipe)
    rebuilt = counts.transitions.copy()
    for f in factors.state().answers:
        if f.question.row is not None:
            rebuilt[f.question.row] += f.site
    np.testing.assert_allclose(rebuilt, factors.model.transitions, atol=1e-9)
    assert not np.allclose(factors.model.transitions, projected.model.transitions)


def test_refining_twice_without_counts_changes_nothing(task, engine, recipe):
    learner, _ = answered_session(task, engine, recipe, LearnerOptions(), demos=2)
    before = learner.model.copy()
    learner.refine()
    np.testing.assert_array_equal(before.transitions, learner.model.transitions)


def test_review_asks_at_most_its_budget_after_a_demonstration(task, engine, recipe):
    learner = make(task, engine, "A", options=LearnerOptions(review_questions=3))
    for a in recipe:
        turn = learner.observe(a)
        if turn.question is not None:
            learner.answer(turn.question, "dont_know")
    asked = []
    while (turn := learner.review()).question is not None:
        asked.append(turn.question)
        learner.answer(turn.question, turn.question.answers[0])
    assert len(asked) == 3
    in_context = {q for t, a in enumerate(recipe)
                  for q in question_pool(task, recipe[t - 1] if t else None, a)}
    assert set(asked) <= in_context
    assert make(task, engine, "P", options=LearnerOptions(review_questions=3)).review().question \
        is None


def test_context_penalty_prefers_the_current_step(task, engine, recipe):
    plain = make(task, engine, "A")
    penalised = make(task, engine, "A", options=LearnerOptions(context_penalty=10.0))
    for learner in (plain, penalised):
        learner.observe(recipe[0])
        learner.answer(learner.pending, "dont_know")
    kinds = {learner.observe(recipe[1]).question.kind for learner in (penalised,)}
    assert kinds <= {Kind.FFQ, Kind.FDQ}


def test_follow_up_asks_more_about_the_step_just_seen(task, engine, recipe):
    learner = make(task, engine, "A")
    first = learner.observe(recipe[1]).question
    learner.answer(first, first.answers[0])
    second = learner.follow_up().question
    assert second is not None and second != first
    assert second in question_pool(task, None, recipe[1])  # the step just seen: a start
    learner.answer(second, second.answers[0])
    assert learner.questions_asked == 2
    assert make(task, engine, "P").follow_up().question is None
    end = make(task, engine, "A")
    end.observe(task.index(task.end_action))
    assert end.follow_up().question is None  # nothing is asked after the end action


def test_min_gain_leaves_out_questions_worth_less(task, engine, recipe):
    """A asks at a step only a question whose score is at most -min_gain; turned off it asks
    the best one whatever its score."""
    plain = make(task, engine, "A")
    turn = plain.observe(recipe[0])
    assert turn.question is not None and turn.score < 0
    below = make(task, engine, "A", options=LearnerOptions(min_gain=-turn.score * 0.5))
    assert below.observe(recipe[0]).question == turn.question
    above = make(task, engine, "A", options=LearnerOptions(min_gain=-turn.score * 2))
    skipped = above.observe(recipe[0])
    assert skipped.question is None and skipped.best_score == pytest.approx(turn.score)
    assert above.questions_asked == 0


def test_answer_weight_keeps_a_share_of_the_shift(task, engine, recipe):
    full, half = (make(task, engine, "A", options=LearnerOptions(answer_weight=w))
                  for w in (1.0, 0.5))
    for learner in (full, half):
        turn = learner.observe(recipe[0])
        learner.answer(turn.question, turn.question.answers[0])
    q = full.state().answers[0].question
    before = TaskModel.from_prior(task)
    before.observe(None, recipe[0])
    np.testing.assert_allclose(half.model.row(q.row) - before.row(q.row),
                               0.5 * (full.model.row(q.row) - before.row(q.row)), atol=1e-12)


def test_risk_criterion_scores_the_expected_kl_to_the_mean(task, engine, recipe):
    model = TaskModel.from_prior(task)
    pool = question_pool(task, None, recipe[0])
    scores = score_pool(model, pool, engine, Criterion.RISK)
    n = int(np.argmin(scores.scores))
    ev = scores.evaluations[n]
    want = (ev.probability @ dirichlet.mean_risk(ev.posterior)
            - dirichlet.mean_risk(model.row(pool[n].row)))
    assert scores.scores[n] == pytest.approx(want) and want < 0


def test_learner_options_are_checked():
    for bad in ({"answer_model": "twice"}, {"plausibility_floor": 1.0},
                {"context_penalty": -1.0}, {"review_questions": -1}, {"step_questions": 0},
                {"answer_weight": 0.0}, {"answer_weight": 1.5}, {"min_gain": -0.1}):
        with pytest.raises(ValueError):
            LearnerOptions(**bad)


def test_restored_learner_continues_bit_for_bit(task, engine, recipe):
    """Mid-demonstration, with answer factors, done actions and stale rows in the state."""
    options = LearnerOptions(review_questions=2)
    learner, _ = answered_session(task, engine, recipe, options, demos=2, review=True)
    learner.begin_demonstration()
    for a in recipe[:2]:
        turn = learner.observe(a)
        learner.answer(turn.question, turn.question.answers[1])
    saved = learner.state()
    assert saved.done == tuple(recipe[:2]) and saved.stale and saved.answers
    twin = make(task, engine, "A", options=options)
    twin.restore(saved)
    twin.rng = np.random.default_rng(0)
    learner.rng = np.random.default_rng(0)
    for a in recipe[2:]:
        turns = [x.observe(a) for x in (learner, twin)]
        assert turns[0].question == turns[1].question
        if turns[0].question is not None:
            for x, t in zip((learner, twin), turns, strict=True):
                x.answer(t.question, t.question.answers[0])
    np.testing.assert_array_equal(learner.model.transitions, twin.model.transitions)
    # The saved state is a copy: going on changed nothing in it.
    assert saved.done == tuple(recipe[:2])
    with pytest.raises(ValueError, match="done"):
        twin.restore(replace(saved, done=(task.k,)))


def test_watch_is_observe_with_the_prediction_and_the_summary_bit_for_bit(task, engine, recipe):
    """Learner.watch, the one call a service makes per action, gives what scoring the
    prediction, counting, observe, the entropies and predict_next give in that order."""
    watcher, twin = (make(task, engine, "R", seed=3) for _ in range(2))
    k = task.k
    counts, twin_counts = (TaskModel(np.zeros(k), np.zeros((k, k))) for _ in range(2))
    for demo in range(2):
        for a in recipe:
            w = watcher.watch(a, counts)
            previous = twin.previous
            foreseen = score_prediction(twin.model, previous, a)
            twin_counts.observe(previous, a)
            turn = twin.observe(a)
            h_start, h_rows = twin.model.entropies()
            predicted, p = twin.predict_next()
            assert (w.previous, w.prediction, w.turn.question) == (previous, foreseen,
                                                                    turn.question)
            assert w.turn.score == turn.score and w.turn.best_score == turn.best_score
            assert (w.summary.start_entropy, w.summary.predicted_next,
                    w.summary.predicted_probability) == (h_start, predicted, p)
            np.testing.assert_array_equal(w.summary.row_entropy, h_rows)
            if turn.question is not None:  # answered alike, so that the models go on alike
                for learner, q in ((watcher, w.turn.question), (twin, turn.question)):
                    learner.answer(q, q.answers[demo % len(q.answers)])
        for learner in (watcher, twin):
            learner.begin_demonstration()
    np.testing.assert_array_equal(watcher.model.transitions, twin.model.transitions)
    np.testing.assert_array_equal(watcher.model.start, twin.model.start)
    np.testing.assert_array_equal(counts.transitions, twin_counts.transitions)
    assert counts.start[recipe[0]] == 2 and watcher.watch(recipe[0]).previous is None
