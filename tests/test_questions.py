"""The in-context query pool (method §2), the wording of questions and answers, and the
questions' codec to and from the wire."""

import re
from collections import Counter
from pathlib import Path

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from taskpref.schemas import questions as wire
from taskpref.schemas.files import default_task_path, load_task
from taskpref.schemas.messages import QuestionAsked
from taskpref.services.core.memberships import Memberships, Rising
from taskpref.services.core.questions import (
    CHOICE_KINDS,
    DONT_KNOW,
    FREQUENCY_KINDS,
    Kind,
    Question,
    question_pool,
)
from taskpref.services.core.task import Task
from taskpref.services.core.wording import answer_options, word_answer, word_question


def kinds(pool):
    return Counter(q.kind for q in pool)


def find(pool, **fields):
    """The one question of the pool with these field values."""
    hits = [q for q in pool if all(getattr(q, k) == v for k, v in fields.items())]
    assert len(hits) == 1, (fields, hits)
    return hits[0]


# -- the sandwich task --------------------------------------------------------------------


def test_sandwich_pool_at_first_step(task):
    assert task.k == 9 and task.end_action == "serve"
    pool = question_pool(task, None, task.index("bread"))
    assert kinds(pool) == {Kind.SFQ: 3, Kind.SDQ: 8, Kind.FFQ: 24, Kind.FDQ: 28}
    assert len(pool) == 63


def test_sandwich_pool_at_later_step(task):
    pool = question_pool(task, task.index("bread"), task.index("butter"))
    assert kinds(pool) == {Kind.PFQ: 3, Kind.FFQ: 24, Kind.PDQ: 7, Kind.FDQ: 28}
    assert len(pool) == 62


def test_sandwich_pool_after_end_action_is_empty(task):
    assert question_pool(task, task.index("cheese"), task.index("serve")) == []
    assert question_pool(task, None, task.index("serve")) == []


def test_sandwich_pool_after_repeated_action(task):
    bread = task.index("bread")
    pool = question_pool(task, bread, bread)
    assert kinds(pool) == {Kind.FFQ: 24, Kind.FDQ: 28}


# -- property test over synthetic tasks ---------------------------------------------------


def _memberships(n_adverbs: int) -> Memberships:
    if n_adverbs == 3:
        return Memberships.default()
    frequency = {f"f{i}": Rising(0.1 + 0.8 * i / n_adverbs, 0.05) for i in range(n_adverbs)}
    return Memberships.from_shapes(frequency, Rising(0.15, 0.02))


@st.composite
def contexts(draw):
    k = draw(st.integers(3, 15))
    n_adverbs = draw(st.integers(1, 4))
    task = Task.synthetic(k, memberships=_memberships(n_adverbs))
    previous = draw(st.one_of(st.none(), st.integers(0, k - 1)))
    current = draw(st.integers(0, k - 1))
    return task, previous, current


def expected_counts(task, previous, current):
    k, f = task.k, len(task.adverbs)
    if task.is_end(current):
        return {}
    counts = {Kind.FFQ: (k - 1) * f, Kind.FDQ: (k - 1) * (k - 2) // 2}
    if previous is None:
        counts |= {Kind.SFQ: f, Kind.SDQ: k - 1}
    elif previous != current and not task.is_end(previous):
        counts |= {Kind.PFQ: f, Kind.PDQ: k - 2}
    return counts


@settings(max_examples=300, deadline=None)
@given(contexts())
def test_pool_properties(context):
    task, previous, current = context
    pool = question_pool(task, previous, current)
    end = task.end_index

    assert dict(kinds(pool)) == expected_counts(task, previous, current)
    assert len(set(pool)) == len(pool), "a question appears twice"
    if task.is_end(current):
        assert pool == []
    if previous == current or (previous is not None and task.is_end(previous)):
        assert not any(q.kind in (Kind.PFQ, Kind.PDQ) for q in pool)

    fdq_pairs = []
    for q in pool:
        assert q.pre != end, f"{q} has the end action as a_pre"
        # Which row the question touches.
        if q.kind in (Kind.SFQ, Kind.SDQ):
            assert q.pre is None and q.row is None
        elif q.kind in (Kind.PFQ, Kind.PDQ):
            assert q.pre == previous and q.row == previous
        else:
            assert q.pre == current and q.row == current
        if q.kind in FREQUENCY_KINDS:
            assert q.is_frequency and q.family == "FQ"
            assert q.adverb in task.adverbs and q.choices is None
            assert 0 <= q.post < task.k
            assert q.post != q.pre
            if q.kind in (Kind.SFQ, Kind.PFQ):
                assert q.post == current
            assert q.answers == ("yes", "no", DONT_KNOW)
        else:
            assert q.kind in CHOICE_KINDS and not q.is_frequency and q.family == "DQ"
            assert q.post is None and q.adverb is None
            c1, c2 = q.choices
            assert 0 <= c1 < task.k and 0 <= c2 < task.k
            assert c1 != c2
            assert q.pre not in (c1, c2)
            if q.kind in (Kind.SDQ, Kind.PDQ):
                assert c1 == current
            if q.kind is Kind.FDQ:
                fdq_pairs.append(frozenset(q.choices))
            assert q.answers[-1] == DONT_KNOW and len(q.answers) == 5
    assert len(set(fdq_pairs)) == len(fdq_pairs), "FDQ pairs must be unordered and unique"
    if not task.is_end(current):
        others = [a for a in range(task.k) if a != current]
        assert set(fdq_pairs) == {
            frozenset((a, b)) for n, a in enumerate(others) for b in others[n + 1 :]
        }
        ffq = {(q.post, q.adverb) for q in pool if q.kind is Kind.FFQ}
        assert ffq == {(a, f) for a in others for f in task.adverbs}


# -- wording ------------------------------------------------------------------------------


def test_frequency_wording(task):
    ham, cheese = task.index("ham"), task.index("cheese")
    pfq_pool = question_pool(task, ham, cheese)
    ffq_pool = question_pool(task, task.index("bread"), ham)
    for pool, kind in ((pfq_pool, Kind.PFQ), (ffq_pool, Kind.FFQ)):
        q = find(pool, kind=kind, pre=ham, post=cheese, adverb="always")
        assert word_question(task, q) == "After adding ham, do you always add cheese?"
        q = find(pool, kind=kind, pre=ham, post=cheese, adverb="sometimes")
        assert word_question(task, q) == "After adding ham, do you sometimes add cheese?"
        q = find(pool, kind=kind, pre=ham, post=cheese, adverb="never")
        assert word_question(task, q) == "After adding ham, you never add cheese, am I right?"


def test_choice_wording(task):
    bread, butter, mayo = (task.index(a) for a in ("bread", "butter", "mayo"))
    fdq = find(question_pool(task, None, bread), kind=Kind.FDQ, choices=(butter, mayo))
    assert (
        word_question(task, fdq)
        == "After taking the bread, do you prefer to spread butter or spread mayo?"
    )
    ham, cheese, lettuce = (task.index(a) for a in ("ham", "cheese", "lettuce"))
    pdq = find(question_pool(task, ham, cheese), kind=Kind.PDQ, choices=(cheese, lettuce))
    assert (
        word_question(task, pdq)
        == "After adding ham, do you prefer to add cheese or add lettuce?"
    )


def test_start_wording(task):
    bread, butter = task.index("bread"), task.index("butter")
    pool = question_pool(task, None, bread)
    sfq = find(pool, kind=Kind.SFQ, adverb="always")
    assert word_question(task, sfq) == "Do you always start by taking the bread?"
    sfq = find(pool, kind=Kind.SFQ, adverb="never")
    assert word_question(task, sfq) == "You never start by taking the bread, am I right?"
    sdq = find(pool, kind=Kind.SDQ, choices=(bread, butter))
    assert (
        word_question(task, sdq)
        == "Do you prefer to start by taking the bread or by spreading butter?"
    )


def test_every_question_is_worded(task):
    acts = task.actions
    for previous in (None, *range(task.k)):
        for current in range(task.k):
            for q in question_pool(task, previous, current):
                text = word_question(task, q)
                assert text.endswith("?") and text[0].isupper()
                assert "do you never" not in text.lower()
                if q.pre is not None:
                    assert text.startswith(f"After {acts[q.pre].after}, "), text
                named = (q.post,) if q.is_frequency else q.choices
                for a in named:
                    assert acts[a].imperative in text or acts[a].after in text, text


def test_answer_options(task):
    bread, butter, mayo = (task.index(a) for a in ("bread", "butter", "mayo"))
    pool = question_pool(task, None, bread)
    fq = find(pool, kind=Kind.FFQ, post=butter, adverb="always")
    assert answer_options(task, fq) == [("yes", "Yes"), ("no", "No"), (DONT_KNOW, "I don't know")]
    dq = find(pool, kind=Kind.FDQ, choices=(butter, mayo))
    options = answer_options(task, dq)
    assert options[-1] == (DONT_KNOW, "I don't know")
    assert [a for a, _ in options] == list(dq.answers)
    texts = dict(options)
    assert texts["first"] == "Butter" and texts["second"] == "Mayo"
    assert "Butter" not in texts["either"] and "Mayo" not in texts["neither"]
    for q in pool:
        options = answer_options(task, q)
        assert options[-1] == (DONT_KNOW, "I don't know")
        assert len({t for _, t in options}) == len(options), "button texts must differ"


def test_word_answer_rejects_foreign_answers(task):
    pool = question_pool(task, None, task.index("bread"))
    fq = next(q for q in pool if q.is_frequency)
    dq = next(q for q in pool if not q.is_frequency)
    for q, bad in ((fq, "either"), (fq, "first"), (dq, "yes"), (dq, "no"), (fq, "maybe")):
        with pytest.raises(ValueError, match=repr(bad)):
            word_answer(task, q, bad)
    with pytest.raises(ValueError, match="dont_know"):
        word_answer(task, dq, "yes")


def test_question_is_hashable_value():
    a = Question(Kind.FDQ, pre=0, choices=(1, 2))
    assert a == Question(Kind.FDQ, pre=0, choices=(1, 2))
    assert a != Question(Kind.FDQ, pre=0, choices=(1, 3))
    assert len({a, Question(Kind.FDQ, pre=0, choices=(1, 2))}) == 1


# -- the wire's codec (taskpref.schemas.questions) -----------------------------------------


ROOT = Path(__file__).resolve().parent.parent
RECORDINGS = [ROOT / "tests" / "data" / "legacy-demo.mcap", ROOT / "docs" / "terminal-session.mcap"]


def test_every_pool_question_goes_to_the_wire_and_back(task):
    n = 0
    for previous in [None, *range(task.k)]:
        for current in range(task.k):
            for q in question_pool(task, previous, current):
                w = wire.to_wire(task, q)
                assert wire.from_wire(task, w) == q
                assert wire.from_key(wire.key_of(w)) == w
                assert wire.from_fields(**wire.fields_of(w)) == w
                assert msgspec.json.decode(msgspec.json.encode(w), type=wire.WireQuestion) == w
                n += 1
    assert n > 500


def test_the_fields_and_keys_are_the_wires(task):
    ffq = Question(Kind.FFQ, pre=task.index("ham"), post=task.index("cheese"), adverb="always")
    sdq = Question(Kind.SDQ, choices=(task.index("bread"), task.index("butter")))
    assert wire.question_fields(task, ffq) == {"kind": "FFQ", "pre": "ham", "post": "cheese",
                                               "adverb": "always", "choices": []}
    assert wire.question_fields(task, sdq) == {"kind": "SDQ", "pre": None, "post": None,
                                               "adverb": None, "choices": ["bread", "butter"]}
    assert wire.question_key(task, ffq) == "FFQ:ham>cheese:always"
    assert wire.question_key(task, sdq) == "SDQ:>bread|butter"


@pytest.mark.parametrize("path", RECORDINGS, ids=lambda p: p.name)
def test_recorded_questions_are_read_and_written_as_recorded(path):
    """Every question of a recording read with the codec and written back: the JSON values
    recorded, and every pool key found again."""
    from taskpref.schemas.keys import decoder_for

    task = load_task(default_task_path())
    asked = pool = 0
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if not channel.topic.endswith("/question"):
                continue
            m = decoder_for("question").decode(message.data)
            for s in getattr(m, "pool", []):
                assert wire.key_of(wire.from_key(s.question_id)) == s.question_id
                pool += 1
            if isinstance(m, QuestionAsked):
                recorded = msgspec.json.decode(message.data)
                written = wire.question_fields(task, wire.read_question(task, m))
                assert written == {k: recorded[k] for k in written}
                asked += 1
    assert asked > 0 and pool > 0


@pytest.mark.parametrize(("key", "says"), [
    ("XYZ:bread>ham:always", "not KIND:pre>post:adverb"),
    ("nonsense", "not KIND:pre>post:adverb"),
    ("PDQ:bread>ham", "PDQ needs choice|choice"),
    ("FFQ:bread>ham", "FFQ needs post:adverb"),
    ("SFQ:ham>bread:always", "SFQ takes no pre, got 'ham'"),
    ("FFQ:>bread:always", "FFQ needs pre"),
    ("FDQ:bread>ham|ham", "FDQ needs 2 different choices, got 'ham' twice"),
])
def test_a_bad_key_is_one_error_naming_it(key, says):
    with pytest.raises(ValueError, match=re.escape(f"question key {key!r}: {says}")):
        wire.from_key(key)


@pytest.mark.parametrize(("fields", "says"), [
    (dict(kind="ABC", pre=None, post=None, adverb=None), "unknown question kind 'ABC'"),
    (dict(kind="SFQ", pre="ham", post="bread", adverb="always"), "SFQ takes no pre"),
    (dict(kind="FFQ", pre="ham", post=None, adverb="always"), "FFQ needs post"),
    (dict(kind="FFQ", pre="ham", post="bread", adverb="always", choices=["a", "b"]),
     "FFQ takes no choices"),
    (dict(kind="PDQ", pre="ham", post=None, adverb=None, choices=["a"]), "PDQ needs 2 choices"),
    (dict(kind="PDQ", pre="ham", post="bread", adverb=None, choices=["a", "b"]),
     "PDQ takes no post"),
])
def test_fields_that_do_not_fit_the_kind_are_named(fields, says):
    with pytest.raises(ValueError, match=re.escape(says)):
        wire.from_fields(**fields)


def test_a_question_that_does_not_fit_the_task_names_the_field_and_the_action(task):
    with pytest.raises(ValueError, match="post: unknown action 'toast'"):
        wire.from_wire(task, wire.FFQ(pre="bread", post="toast", adverb="always"))
    with pytest.raises(ValueError, match=r"choices\[1\]: unknown action 'pickles'"):
        wire.from_wire(task, wire.PDQ(pre="bread", choices=("ham", "pickles")))
    with pytest.raises(ValueError, match="adverb 'often' is not one of never, sometimes, always"):
        wire.from_wire(task, wire.SFQ(post="bread", adverb="often"))
