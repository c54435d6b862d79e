"""Task and virtual-user TOML files: the shipped data, custom values and the errors of bad files."""

import pickle

import numpy as np
import pytest
from taskpref.schemas.files import (
    DEPLOY_DIR,
    FileFormatError,
    default_task_path,
    default_user_paths,
    load_task,
    load_user,
    load_users,
    parse_task,
)
from taskpref.services.core.memberships import (
    CHOICE_ANSWERS,
    Falling,
    Memberships,
    PiecewiseLinear,
    Remainder,
    Rising,
    Window,
)
from taskpref.services.core.task import Task
from taskpref.services.sim.virtual_users import AnyOrder, Do, Maybe, OneOf

GRID = np.linspace(0.0, 1.0, 401)

SANDWICH_IDS = (
    "bread", "butter", "mayo", "ham", "salami", "cheese", "lettuce", "tomato", "serve",
)

# A small valid task; bad files are this with one thing changed.
TASK = """\
name = "toast"
description = "a test task"
end_action = "eat"

[[actions]]
id = "bread"
label = "Bread"
imperative = "take the bread"
after = "taking the bread"

[[actions]]
id = "jam"
label = "Jam"
imperative = "spread jam"
after = "spreading jam"

[[actions]]
id = "eat"
label = "Eat"
imperative = "eat the toast"
after = "eating the toast"
"""

USER = """\
name = "jammy"
task = "toast"

[[steps]]
kind = "do"
action = "bread"

[[steps]]
kind = "maybe"
action = "jam"
p = 0.5

[[steps]]
kind = "do"
action = "eat"
"""


@pytest.fixture(scope="module")
def sandwich() -> Task:
    return load_task(default_task_path())


@pytest.fixture(scope="module")
def toast() -> Task:
    return parse_task(TASK, path="toast.toml")


def write(tmp_path, name: str, text: str):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def assert_same_memberships(got: Memberships, want: Memberships) -> None:
    assert got.adverbs == want.adverbs
    for adverb in want.adverbs:
        np.testing.assert_allclose(got.frequency[adverb](GRID), want.frequency[adverb](GRID))
    p1, p2 = np.meshgrid(GRID[::8], GRID[::8])
    keep = p1 + p2 <= 1.0
    for answer in CHOICE_ANSWERS:
        np.testing.assert_allclose(
            got.choice[answer](p1[keep], p2[keep]), want.choice[answer](p1[keep], p2[keep])
        )
    np.testing.assert_allclose(got.present(GRID), want.present(GRID))


# --------------------------------------------------------------------------------------------
# The shipped task and users


def test_paths_point_into_the_repository():
    assert DEPLOY_DIR.is_dir()
    assert default_task_path() == DEPLOY_DIR / "tasks" / "sandwich.toml"
    assert [p.name for p in default_user_paths()] == [
        "classic.toml", "deli.toml", "garden.toml", "stacked.toml",
    ]


def test_shipped_task(sandwich):
    assert sandwich.name == "sandwich"
    assert sandwich.k == 9
    assert sandwich.ids == SANDWICH_IDS
    assert sandwich.end_action == "serve"
    assert sandwich.end_index == 8
    assert sandwich.description
    ham = sandwich.actions[sandwich.index("ham")]
    assert (ham.label, ham.imperative, ham.after) == ("Ham", "add ham", "adding ham")
    np.testing.assert_array_equal(sandwich.start_prior, np.ones(9))
    np.testing.assert_array_equal(sandwich.transition_prior, np.ones((9, 9)))


def test_shipped_memberships_are_the_defaults(sandwich):
    default = Memberships.default()
    assert_same_memberships(sandwich.memberships, default)
    assert dict(sandwich.memberships.frequency) == dict(default.frequency)


def test_task_without_optional_sections_gets_the_defaults(toast):
    assert toast.ids == ("bread", "jam", "eat")
    assert toast.end_action == "eat"
    assert toast.description == "a test task"
    assert_same_memberships(toast.memberships, Memberships.default())
    np.testing.assert_array_equal(toast.start_prior, np.ones(3))
    np.testing.assert_array_equal(toast.transition_prior, np.ones((3, 3)))


def test_end_action_is_optional():
    task = parse_task(TASK.replace('end_action = "eat"\n', ""))
    assert task.end_action is None


@pytest.mark.parametrize("path", default_user_paths(), ids=lambda p: p.stem)
def test_shipped_users_demonstrate(sandwich, path):
    user = load_user(path, sandwich)
    assert user.name == path.stem
    assert len(user.description) > 40
    rng = np.random.default_rng(0)
    for _ in range(50):
        demo = user.demonstrate(sandwich, rng)
        assert demo and all(isinstance(i, int) and 0 <= i < sandwich.k for i in demo)
        assert demo[-1] == sandwich.end_index
        assert sandwich.end_index not in demo[:-1]
        assert demo[0] == sandwich.index("bread")


def test_shipped_users_recipes(sandwich):
    users = {u.name: u for u in load_users(default_user_paths(), sandwich)}
    assert users["classic"].steps == (
        Do("bread"), Do("butter"), Do("ham"), Do("cheese"), Maybe("tomato", 0.3), Do("serve"),
    )
    assert users["deli"].steps == (
        Do("bread"),
        OneOf(("butter", "mayo"), (0.5, 0.5)),
        OneOf(("ham", "salami"), (0.7, 0.3)),
        Maybe("cheese", 0.6),
        Do("serve"),
    )
    assert users["garden"].steps == (
        Do("bread"),
        Do("mayo"),
        AnyOrder(("cheese", "lettuce", "tomato"), (1.0, 0.8, 0.8)),
        Do("serve"),
    )
    assert users["stacked"].steps == (
        Do("bread"),
        Do("butter"),
        AnyOrder(("ham", "salami", "cheese"), (1.0, 0.5, 1.0)),
        Maybe("lettuce", 0.5),
        Do("bread"),
        Do("serve"),
    )


# --------------------------------------------------------------------------------------------
# Custom values


def test_custom_priors(tmp_path):
    text = TASK + """
[priors]
default = 0.5
start = { bread = 5.0 }
[priors.transitions.bread]
jam = 2.0
eat = 3
[priors.transitions.jam]
eat = 4.0
"""
    task = load_task(write(tmp_path, "priors.toml", text))
    np.testing.assert_array_equal(task.start_prior, [5.0, 0.5, 0.5])
    np.testing.assert_array_equal(
        task.transition_prior, [[0.5, 2.0, 3.0], [0.5, 0.5, 4.0], [0.5, 0.5, 0.5]]
    )


def test_custom_memberships(tmp_path):
    text = TASK + """
[memberships]
adverbs = ["never", "rarely", "sometimes", "often", "mostly", "always"]
[memberships.present]
center = 0.2
width = 0.05
[memberships.frequency.never]
shape = "falling"
center = 0.05
width = 0.01
[memberships.frequency.rarely]
shape = "window"
low = 0.05
high = 0.3
width_low = 0.02
width_high = 0.04
[memberships.frequency.often]
shape = "points"
points = [[0.0, 0.0], [0.5, 0.0], [0.7, 1.0], [0.9, 0.0], [1.0, 0.0]]
[memberships.frequency.mostly]
shape = "remainder"
"""
    task = load_task(write(tmp_path, "memberships.toml", text))
    m = task.memberships
    assert task.adverbs == ("never", "rarely", "sometimes", "often", "mostly", "always")
    never = Falling(0.05, 0.01)
    rarely = Window(0.05, 0.3, 0.02, 0.04)
    often = PiecewiseLinear(((0.0, 0.0), (0.5, 0.0), (0.7, 1.0), (0.9, 0.0), (1.0, 0.0)))
    always = Rising(0.85, 0.025)  # the default shape, as the file does not give one
    fixed = (never, rarely, often, always)
    assert m.frequency["never"] == never
    assert m.frequency["rarely"] == rarely
    assert m.frequency["often"] == often
    assert m.frequency["always"] == always
    assert m.frequency["sometimes"] == Remainder(fixed)
    assert m.frequency["mostly"] == Remainder(fixed)
    np.testing.assert_allclose(m.frequency["often"](np.array([0.6, 0.7, 0.8])), [0.5, 1.0, 0.5])
    np.testing.assert_allclose(
        m.frequency["sometimes"](GRID),
        np.clip(1.0 - sum(f(GRID) for f in fixed), 0.0, 1.0),
    )
    np.testing.assert_allclose(m.present(GRID), Rising(0.2, 0.05)(GRID))
    assert_same_memberships(m, Memberships.from_shapes(m.frequency, Rising(0.2, 0.05)))
    h = Rising(0.2, 0.05)
    np.testing.assert_allclose(m.choice["first"](0.3, 0.1), h(0.3) * (1 - h(0.1)))


def test_user_defaults(toast, tmp_path):
    text = """\
name = "plain"
[[steps]]
kind = "one_of"
actions = ["bread", "jam"]
[[steps]]
kind = "any_order"
actions = ["jam", "bread"]
"""
    user = load_user(write(tmp_path, "plain.toml", text), toast)
    assert user.description == ""
    assert user.steps == (OneOf(("bread", "jam"), None, 1.0), AnyOrder(("jam", "bread"), None))
    demo = user.demonstrate(toast, np.random.default_rng(0))
    assert demo[-1] == toast.end_index


def test_duplicate_user_names(toast, tmp_path):
    a = write(tmp_path, "a.toml", USER)
    b = write(tmp_path, "b.toml", USER)
    with pytest.raises(FileFormatError, match=r"b\.toml: \$\.name: .*unique.*a\.toml"):
        load_users([a, b], toast)


def test_error_attributes_and_pickling(tmp_path):
    path = write(tmp_path, "attrs.toml", TASK.replace('label = "Jam"', "label = 7"))
    with pytest.raises(FileFormatError) as info:
        load_task(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.path, err.field) == (str(path), "$.actions[1].label")
    assert "str" in err.reason
    assert str(err) == f"{path}: $.actions[1].label: {err.reason}"
    again = pickle.loads(pickle.dumps(err))
    assert (again.path, again.field, again.reason, str(again)) == (
        err.path, err.field, err.reason, str(err),
    )


def test_syntax_error_has_line_and_column(tmp_path):
    path = write(tmp_path, "syntax.toml", TASK.replace('label = "Jam"', "label = Jam"))
    with pytest.raises(FileFormatError) as info:
        load_task(path)
    assert info.value.line == 13
    assert info.value.column is not None
    assert "line 13" in str(info.value)
    assert info.value.field == "$"


# --------------------------------------------------------------------------------------------
# Bad files: (file name, text, field path, a word of the reason)

BAD_TASKS = [
    ("syntax", TASK + "[priors\n", "$", "line 22"),
    ("unterminated", TASK.replace('"Bread"', '"Bread'), "$", "line 7"),
    ("wrong_type", TASK.replace('imperative = "spread jam"', "imperative = 3"),
     "$.actions[1].imperative", "str"),
    ("empty_label", TASK.replace('label = "Jam"', 'label = ""'), "$.actions[1].label", "length"),
    ("bad_id", TASK.replace('id = "jam"', 'id = "jam jar"'), "$.actions[1].id", "regex"),
    ("one_action", TASK.split("[[actions]]\nid = \"jam\"")[0].replace('end_action = "eat"', ""),
     "$.actions", "length >= 2"),
    ("missing_name", TASK.replace('name = "toast"\n', ""), "$.name", "missing"),
    ("negative_present_width", TASK + "[memberships.present]\nwidth = -0.02\n",
     "$.memberships.present.width", "> 0"),
    ("negative_width", TASK + '[memberships.frequency.never]\nshape = "falling"\n'
     "center = 0.07\nwidth = -0.015\n", "$.memberships.frequency.never.width", "> 0"),
    ("center_above_one", TASK + '[memberships.frequency.always]\nshape = "rising"\n'
     "center = 1.5\nwidth = 0.02\n", "$.memberships.frequency.always.center", "<= 1"),
    ("unknown_shape", TASK + '[memberships.frequency.never]\nshape = "curvy"\n',
     "$.memberships.frequency.never.shape", "rising"),
    ("missing_shape", TASK + "[memberships.frequency.never]\ncenter = 0.1\nwidth = 0.1\n",
     "$.memberships.frequency.never.shape", "missing"),
    ("shape_field_typo", TASK + '[memberships.frequency.never]\nshape = "falling"\n'
     "centre = 0.1\nwidth = 0.1\n", "$.memberships.frequency.never.centre", "unknown field"),
    ("window_inverted", TASK + '[memberships]\nadverbs = ["often"]\n'
     '[memberships.frequency.often]\nshape = "window"\nlow = 0.6\nhigh = 0.4\n'
     "width_low = 0.02\nwidth_high = 0.02\n", "$.memberships.frequency.often.high", "low"),
    ("points_decreasing", TASK + '[memberships]\nadverbs = ["often"]\n'
     '[memberships.frequency.often]\nshape = "points"\npoints = [[0.0, 0.0], [0.8, 1.0], '
     "[0.5, 0.0]]\n", "$.memberships.frequency.often.points[2][0]", "increasing"),
    ("points_m_above_one", TASK + '[memberships]\nadverbs = ["often"]\n'
     '[memberships.frequency.often]\nshape = "points"\npoints = [[0.0, 0.0], [1.0, 2.0]]\n',
     "$.memberships.frequency.often.points[1][1]", "<= 1"),
    ("adverb_without_shape", TASK + '[memberships]\nadverbs = ["never", "often", "always"]\n',
     "$.memberships.frequency.often", "shape"),
    ("shape_not_an_adverb", TASK + '[memberships.frequency.often]\nshape = "remainder"\n',
     "$.memberships.frequency.often", "adverbs"),
    ("only_remainders", TASK + '[memberships]\nadverbs = ["sometimes"]\n',
     "$.memberships.frequency", "remainder"),
    ("duplicate_adverb", TASK + '[memberships]\nadverbs = ["never", "always", "never"]\n',
     "$.memberships.adverbs[2]", "unique"),
    ("no_adverbs", TASK + "[memberships]\nadverbs = []\n", "$.memberships.adverbs", "length"),
    ("unknown_start", TASK + "[priors]\nstart = { toast = 2.0 }\n",
     "$.priors.start.toast", "unknown action"),
    ("negative_start", TASK + "[priors]\nstart = { jam = -2.0 }\n",
     "$.priors.start.jam", "> 0"),
    ("infinite_start", TASK + "[priors]\nstart = { jam = inf }\n",
     "$.priors.start.jam", "finite"),
    ("string_start", TASK + '[priors]\nstart = { jam = "2" }\n', "$.priors.start.jam", "float"),
    ("zero_default", TASK + "[priors]\ndefault = 0\n", "$.priors.default", "> 0"),
    ("unknown_row_key", TASK + "[priors.transitions.bread]\nbutter = 2.0\n",
     "$.priors.transitions.bread.butter", "unknown action"),
    ("unknown_row", TASK + "[priors.transitions.butter]\njam = 2.0\n",
     "$.priors.transitions.butter", "unknown action"),
    ("row_not_table", TASK + "[priors]\ntransitions = { bread = 2.0 }\n",
     "$.priors.transitions.bread", "object"),
    ("negative_row_value", TASK + "[priors.transitions.bread]\njam = -1.0\n",
     "$.priors.transitions.bread.jam", "> 0"),
    ("quoted_key", TASK + '[priors]\nstart = { "jam jar" = 2.0 }\n',
     '$.priors.start["jam jar"]', "unknown action"),
    ("duplicate_ids", TASK.replace('id = "eat"', 'id = "jam"').replace('"eat"', '"jam"'),
     "$.actions[2].id", "unique"),
    ("end_not_an_action", TASK.replace('end_action = "eat"', 'end_action = "serve"'),
     "$.end_action", "unknown action"),
    ("top_level_typo", TASK.replace("end_action", "end_actoin"), "$.end_actoin", "unknown field"),
    ("action_field_typo", TASK.replace('after = "doing', 'aftr = "doing').replace(
        'after = "spreading jam"', 'aftr = "spreading jam"'), "$.actions[1].aftr",
     "unknown field"),
    ("priors_typo", TASK + "[priors]\ndefualt = 2.0\n", "$.priors.defualt", "unknown field"),
    # Beyond where the learner's fit is exact (services/core/dirichlet.PRIOR_RANGE).
    ("tiny_default", TASK + "[priors]\ndefault = 5e-5\n", "$.priors.default", "from 0.0001"),
    ("huge_start", TASK + "[priors]\nstart = { jam = 2000.0 }\n", "$.priors.start.jam",
     "to 1000"),
]


def test_a_row_of_priors_heavier_than_the_fit_takes_is_refused(tmp_path):
    """Twelve actions at 900: each row sums to 10800, beyond what the fit is exact at."""
    actions = "".join(f'[[actions]]\nid = "a{n}"\nlabel = "A{n}"\nimperative = "do a{n}"\n'
                      f'after = "doing a{n}"\n\n' for n in range(12))
    text = f'name = "big"\n\n{actions}[priors]\ndefault = 900.0\n'
    with pytest.raises(FileFormatError) as info:
        load_task(write(tmp_path, "big.toml", text))
    assert info.value.field == "$.priors.default" and "sum to at most 10000" in str(info.value)
    light = text.replace("default = 900.0", "default = 1.0") + "start = { a0 = 999.0 }\n"
    assert load_task(write(tmp_path, "light.toml", light)).start_prior[0] == 999.0
    heavy = light.replace("default = 1.0", "default = 850.0")  # the start row first
    with pytest.raises(FileFormatError) as info:
        load_task(write(tmp_path, "heavy.toml", heavy))
    assert info.value.field == "$.priors.start", info.value


@pytest.mark.parametrize(
    ("name", "text", "field", "word"), BAD_TASKS, ids=[c[0] for c in BAD_TASKS]
)
def test_bad_task_files(tmp_path, name, text, field, word):
    path = write(tmp_path, f"{name}.toml", text)
    with pytest.raises(FileFormatError) as info:
        load_task(path)
    message = str(info.value)
    assert f"{name}.toml" in message
    assert info.value.field == field, message
    assert f": {field}: " in message
    assert word in info.value.reason, message


def steps(*tables: str) -> str:
    return 'name = "u"\n' + "".join(f"[[steps]]\n{t}\n" for t in tables)


BAD_USERS = [
    ("syntax", USER.replace('p = 0.5', 'p = 0.5.0'), "$", "line 11"),
    ("p_above_one", USER.replace("p = 0.5", "p = 1.5"), "$.steps[1].p", "<= 1"),
    ("p_negative", USER.replace("p = 0.5", "p = -1"), "$.steps[1].p", ">= 0"),
    ("p_string", USER.replace("p = 0.5", 'p = "half"'), "$.steps[1].p", "float"),
    ("unknown_action", USER.replace('action = "jam"', 'action = "butter"'),
     "$.steps[1].action", "unknown action"),
    ("unknown_in_one_of", steps('kind = "one_of"\nactions = ["jam", "honey"]'),
     "$.steps[0].actions[1]", "unknown action"),
    ("unknown_in_any_order", steps('kind = "any_order"\nactions = ["honey", "jam"]'),
     "$.steps[0].actions[0]", "unknown action"),
    ("weights_length", steps('kind = "do"\naction = "bread"',
                             'kind = "one_of"\nactions = ["jam", "bread"]\nweights = [1.0]'),
     "$.steps[1].weights", "2 weights"),
    ("weights_zero", steps('kind = "one_of"\nactions = ["jam", "bread"]\nweights = [0, 0]'),
     "$.steps[0].weights", "positive sum"),
    ("weights_negative", steps('kind = "one_of"\nactions = ["jam", "bread"]\n'
                               "weights = [1.0, -1.0]"), "$.steps[0].weights[1]", ">= 0"),
    ("any_order_p_length", steps('kind = "any_order"\nactions = ["jam", "bread"]\np = [1.0]'),
     "$.steps[0].p", "2 probabilities"),
    ("any_order_p_above_one", steps('kind = "any_order"\nactions = ["jam", "bread"]\n'
                                    "p = [1.0, 1.2]"), "$.steps[0].p[1]", "<= 1"),
    ("empty_one_of", steps('kind = "one_of"\nactions = []'), "$.steps[0].actions", "length"),
    ("unknown_kind", steps('kind = "perhaps"\naction = "jam"'), "$.steps[0].kind", "maybe"),
    ("missing_kind", steps('action = "jam"'), "$.steps[0].kind", "missing"),
    ("missing_p", steps('kind = "maybe"\naction = "jam"'), "$.steps[0].p", "missing"),
    ("step_field_typo", USER.replace("p = 0.5", "prob = 0.5"), "$.steps[1].prob",
     "unknown field"),
    ("field_of_other_kind", steps('kind = "do"\naction = "jam"\np = 0.5'), "$.steps[0].p",
     "unknown field"),
    ("no_steps", 'name = "u"\nsteps = []\n', "$.steps", "length"),
    ("end_in_the_middle", steps('kind = "do"\naction = "eat"', 'kind = "do"\naction = "jam"'),
     "$.steps[0].action", "end action"),
    ("end_in_any_order", steps('kind = "any_order"\nactions = ["jam", "eat"]'),
     "$.steps[0].actions[1]", "end action"),
    ("task_mismatch", USER.replace('task = "toast"', 'task = "sandwich"'), "$.task", "toast"),
    ("user_typo", USER.replace("task =", "tsak ="), "$.tsak", "unknown field"),
]


@pytest.mark.parametrize(
    ("name", "text", "field", "word"), BAD_USERS, ids=[c[0] for c in BAD_USERS]
)
def test_bad_user_files(toast, tmp_path, name, text, field, word):
    path = write(tmp_path, f"{name}.toml", text)
    with pytest.raises(FileFormatError) as info:
        load_user(path, toast)
    message = str(info.value)
    assert f"{name}.toml" in message
    assert info.value.field == field, message
    assert f": {field}: " in message
    assert word in info.value.reason, message


def test_valid_base_files_load(toast, tmp_path):
    """The bad files above are the valid ones with one change: make sure those are valid."""
    user = load_user(write(tmp_path, "jammy.toml", USER), toast)
    assert user.steps == (Do("bread"), Maybe("jam", 0.5), Do("eat"))
    assert load_task(write(tmp_path, "toast.toml", TASK)).ids == toast.ids


# -- recorded users: the Breakfast Actions orders -------------------------------------------

BREAKFAST = ("sandwich", "coffee", "tea", "cereals", "milk")
RECORDED = '''name = "people"
task = "toast"

[provenance]
repository = "https://example.org/repo"

[[people]]
person = "P01"
order = ["bread", "jam"]

[[people]]
person = "P02"
order = ["jam"]
'''


@pytest.mark.parametrize("activity", BREAKFAST)
def test_shipped_breakfast_orders_load_with_provenance(activity):
    task = load_task(DEPLOY_DIR / "tasks" / "breakfast" / f"{activity}.toml")
    user = load_user(DEPLOY_DIR / "datasets" / "breakfast" / f"{activity}.toml", task)
    assert task.name == user.name == f"breakfast-{activity}"
    assert 45 <= len(user.people) <= 52 and len(set(user.people)) == len(user.people)
    provenance = dict(user.provenance)
    assert provenance["repository"] == "https://github.com/hildekuehne/HTK_actionRecognition"
    assert len(provenance["commit"]) == 40
    assert "CVPR 2014" in provenance["citation"] and "GPL" in provenance["licence"]
    assert provenance["folder"] == f"demo_breakfast/segmentation/{activity}/"
    rng = np.random.default_rng(0)
    for _ in range(20):
        demo = user.demonstrate(task, rng)
        assert demo[-1] == task.end_index and task.end_index not in demo[:-1]
    # Every action a person repeated is marked repeatable in the task.
    for order in user.orders:
        for a in {a for a in order if order.count(a) > 1}:
            assert task.actions[task.index(a)].repeatable, (activity, a)


def test_recorded_user_file(toast, tmp_path):
    user = load_user(write(tmp_path, "people.toml", RECORDED), toast)
    assert user.people == ("P01", "P02")
    assert user.orders == (("bread", "jam"), ("jam",))
    assert user.recorded(toast, 1) == [toast.index("jam"), toast.index("eat")]
    assert dict(user.provenance) == {"repository": "https://example.org/repo"}


BAD_RECORDED = [
    ("unknown_action", RECORDED.replace('["jam"]', '["marmite"]'), "$.people[1].order[0]",
     "marmite"),
    ("end_recorded", RECORDED.replace('["jam"]', '["jam", "eat"]'), "$.people[1].order[1]",
     "end action"),
    ("same_person", RECORDED.replace('"P02"', '"P01"'), "$.people[1].person", "unique"),
    ("empty_order", RECORDED.replace('["jam"]', "[]"), "$.people[1].order", "length"),
    ("task_mismatch", RECORDED.replace('task = "toast"', 'task = "tea"'), "$.task", "toast"),
    ("person_typo", RECORDED.replace('person = "P02"', 'persn = "P02"'), "$.people[1].persn",
     "unknown field"),
]


@pytest.mark.parametrize(("name", "text", "field", "word"), BAD_RECORDED,
                         ids=[c[0] for c in BAD_RECORDED])
def test_bad_recorded_user_files(toast, tmp_path, name, text, field, word):
    with pytest.raises(FileFormatError) as info:
        load_user(write(tmp_path, f"{name}.toml", text), toast)
    assert info.value.field == field, str(info.value)
    assert word in info.value.reason, str(info.value)


def test_repeatable_actions(tmp_path):
    task = parse_task(TASK.replace('id = "jam"', 'id = "jam"\nrepeatable = true'))
    assert [a.repeatable for a in task.actions] == [False, True, False]
    sandwich = load_task(default_task_path())
    assert [a.id for a in sandwich.actions if a.repeatable] == ["bread"]
