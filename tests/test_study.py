"""Studies without processes: counterbalancing, study files and their errors, progress, and
the export of a recording made before studies existed.

1. The balanced Latin square: every row an order of all conditions, every condition at
   every position equally often, every condition directly after every other equally often;
   all permutations: n! distinct orders.
2. Study files: the shipped one loads; each mistake is one error naming the file, the line
   and the field.
3. Progress: the next condition, kept across loads; a design changed mid-study is refused;
   a real participant without consent starts nothing.
4. Export: a legacy recording (no TurnEnded, no SessionMeta) gives a row per action.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
from hypothesis import given
from hypothesis import strategies as st
from taskpref.schemas.files import DEPLOY_DIR
from taskpref.schemas.study import StudyFileError, load_study, parse_study
from taskpref.tools import cli
from taskpref.tools.recordings.export import (
    SESSION_COLUMNS,
    TURN_COLUMNS,
    collect,
    tables,
    write_tables,
)
from taskpref.tools.recordings.recording import open_recording
from taskpref.tools.study.counterbalance import all_permutations, balanced_latin_square, orders
from taskpref.tools.study.main import status_lines
from taskpref.tools.study.progress import Progress, participant_orders

DATA = Path(__file__).parent / "data"
TASK = DEPLOY_DIR / "tasks" / "sandwich.toml"

# -- 1. counterbalancing ------------------------------------------------------------------


@given(st.integers(min_value=1, max_value=12))
def test_a_balanced_latin_square_balances_positions_and_predecessors(n):
    rows = balanced_latin_square(n)
    assert len(rows) == (n if n % 2 == 0 or n == 1 else 2 * n)
    for row in rows:
        assert sorted(row) == list(range(n))  # an order of every condition
    for position in range(n):  # every condition equally often at every position
        counts = Counter(row[position] for row in rows)
        assert set(counts) == set(range(n))
        assert set(counts.values()) == {len(rows) // n}
    if n > 1:  # every condition directly after every other equally often
        pairs = Counter((a, b) for row in rows for a, b in itertools.pairwise(row))
        assert set(pairs) == {(a, b) for a in range(n) for b in range(n) if a != b}
        assert set(pairs.values()) == {1 if n % 2 == 0 else 2}


def test_the_first_rows_of_an_even_square_are_latin():
    rows = balanced_latin_square(4)
    assert rows == [[0, 1, 3, 2], [1, 2, 0, 3], [2, 3, 1, 0], [3, 0, 2, 1]]
    for position in range(4):
        assert sorted(row[position] for row in rows) == [0, 1, 2, 3]


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_all_permutations_are_every_order_once(n):
    rows = all_permutations(n)
    assert len(rows) == math.factorial(n)
    assert len({tuple(r) for r in rows}) == len(rows)
    assert all(sorted(r) == list(range(n)) for r in rows)


def test_unknown_counterbalancing_and_no_conditions_are_refused():
    with pytest.raises(ValueError, match="unknown counterbalancing 'random'"):
        orders("random", 3)
    with pytest.raises(ValueError, match="at least one condition"):
        balanced_latin_square(0)


# -- 2. study files -----------------------------------------------------------------------

STUDY = f"""\
name = "lab"
task = "{TASK}"
demos = 2
counterbalance = "latin_square"

[[conditions]]
id = "passive"
strategy = "P"

[[conditions]]
id = "threshold"
strategy = "T"
tau = -0.29
alternate = true

[[conditions]]
id = "active"
strategy = "A"
learner_options = "vocabulary"

[[participants]]
id = "p1"

[[participants]]
id = "p2"
user = "{DEPLOY_DIR / 'users' / 'garden.toml'}"
seed = 7

[[participants]]
id = "p3"
"""


def _line(text: str, fragment: str, nth: int = 0) -> int:
    lines = [n + 1 for n, line in enumerate(text.splitlines()) if fragment in line]
    return lines[nth]


def test_the_shipped_study_loads_with_the_papers_learners():
    study = load_study(DEPLOY_DIR / "studies" / "paper.toml")
    assert [(c.id, c.strategy, c.tau, c.alternate) for c in study.conditions] == [
        ("passive", "P", None, False), ("active", "A", None, True),
        ("threshold", "T", -0.29, True)]
    assert len(study.participants) == len(balanced_latin_square(3))  # each order once
    assert len({tuple(o) for o in participant_orders(study).values()}) == 6


def test_a_study_file_gives_participants_their_rows_and_defaults(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(STUDY)
    study = load_study(path)
    rows = balanced_latin_square(3)
    ids = [c.id for c in study.conditions]
    assert participant_orders(study) == {p: [ids[c] for c in rows[n]]
                                         for n, p in enumerate(["p1", "p2", "p3"])}
    p1, p2, _ = study.participants
    assert (p1.seed, p2.seed, p2.user_name) == (0, 7, "garden")
    assert p1.user_path.name == sorted((DEPLOY_DIR / "users").glob("*.toml"))[0].name
    assert study.session_name("p2", "threshold") == "lab-p2-threshold"
    assert [c.learner_options for c in study.conditions] == ["default", "default", "vocabulary"]


def test_a_study_file_names_shipped_tasks_and_users_as_the_command_line_does(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(_mutate(f'task = "{TASK}"', 'task = "sandwich"').replace(
        'strategy = "A"', 'strategy = "A"\ntask = "breakfast/tea"').replace(
        'id = "p3"', 'id = "p3"\nuser = "breakfast/tea"').replace(
        f'user = "{DEPLOY_DIR / "users" / "garden.toml"}"', 'user = "garden"').replace(
        'id = "p1"', 'id = "p1"\nuser = "breakfast/tea"'))
    with pytest.raises(StudyFileError, match="does not fit the task"):
        load_study(path)  # garden is a sandwich user, not one of tea: every task is checked
    path.write_text(_mutate(f'task = "{TASK}"', 'task = "sandwich"').replace(
        f'user = "{DEPLOY_DIR / "users" / "garden.toml"}"', 'user = "garden"'))
    study = load_study(path)
    assert {c.task_path for c in study.conditions} == {TASK.resolve()}
    assert study.participants[1].user_path == (DEPLOY_DIR / "users" / "garden.toml").resolve()


def test_a_shipped_study_keeps_its_progress_in_the_output_folder(tmp_path, monkeypatch,
                                                                  capsys):
    monkeypatch.chdir(tmp_path)
    assert cli.main(["study", "paper", "status"]) == 0
    lines = capsys.readouterr().out.splitlines()
    expected = Path("out/studies/paper/paper.progress.json")
    assert lines[1].startswith(f"progress {expected}:"), lines[1]
    assert cli.main(["study", "paper", "status", "--virtual", "--out", str(tmp_path / "o")]) == 0
    assert f"progress {tmp_path / 'o' / 'paper.virtual.progress.json'}:" in capsys.readouterr().out
    for option in ("--out", "--progress"):
        inside = DEPLOY_DIR / "studies" / ("x" if option == "--out" else "x.json")
        assert cli.main(["study", "paper", "status", option, str(inside)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{option} {inside}: inside the installed package" in err[0]
    assert not list((DEPLOY_DIR / "studies").glob("*.json"))


def test_a_progress_file_kept_beside_a_study_file_is_still_used(tmp_path, capsys):
    path = tmp_path / "lab.toml"
    path.write_text(STUDY)
    (tmp_path / "lab.progress.json").write_text('{"study": "lab", "participants": {}}')
    assert cli.main(["study", str(path), "status", "--out", str(tmp_path / "o")]) == 0
    assert f"progress {tmp_path / 'lab.progress.json'}:" in capsys.readouterr().out


def test_learner_t_refuses_a_tau_outside_its_criterions_range():
    from taskpref.services.learner.config import LearnerConfig

    for tau, criterion, why in [(5.0, "entropy", "at most 0"), (math.nan, "entropy", "finite"),
                                (-2.0, "mutual_information", "from -1.386 to 0")]:
        with pytest.raises(ValueError, match=why):
            LearnerConfig(strategy="T", tau=tau, criterion=criterion)
    LearnerConfig(strategy="A", tau=5.0)  # only T's threshold
    LearnerConfig(strategy="T", tau=-1.0, criterion="mutual_information")


def test_a_study_file_says_what_the_page_says_per_condition(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(_mutate('demos = 2', 'demos = 2\ntitle = "Help the robot"').replace(
        'strategy = "A"', 'strategy = "A"\nexplain = false\nopening = "Hello."'))
    study = load_study(path)
    assert study.title == "Help the robot"
    assert [(c.id, c.explain, c.opening) for c in study.conditions] == [
        ("passive", True, None), ("threshold", True, None), ("active", False, "Hello.")]
    assert load_study(DEPLOY_DIR / "studies" / "paper.toml").title == "Teach the robot"


def _mutate(old: str, new: str, *, count: int = 1) -> str:
    assert old in STUDY
    return STUDY.replace(old, new, count)


BREAKFAST_USER = DEPLOY_DIR / "datasets" / "breakfast" / "tea.toml"

MISTAKES = [
    # (the study text, the field, the text of the line it is on (or None), the reason)
    (_mutate('strategy = "P"', 'stratgy = "P"'), "$.conditions[0].stratgy",
     'stratgy = "P"', "unknown field 'stratgy'"),
    (_mutate('strategy = "A"', 'strategy = "X"'), "$.conditions[2].strategy",
     'strategy = "X"', 'expected strategy = "P" | "A" | "R" | "T", got '"'X'"),
    (_mutate('id = "active"', 'id = "passive"'), "$.conditions[2].id",
     None, "expected unique ids, 'passive' is also $.conditions[0].id"),
    (_mutate('strategy = "P"', 'strategy = "P"\ntau = -0.3'), "$.conditions[0].tau",
     "tau = -0.3", "expected no tau: it is learner T's threshold"),
    (_mutate('strategy = "A"', 'strategy = "A"\ntask = "nowhere.toml"'),
     "$.conditions[2].task", 'task = "nowhere.toml"', "no such file: 'nowhere.toml'"),
    (_mutate('"latin_square"', '"random"'), "$.counterbalance", "counterbalance =",
     'expected counterbalance = "latin_square" | "permutations", got '"'random'"),
    (_mutate("demos = 2", "demos = 0"), "$.demos", "demos = 0", "Expected `int` >= 1"),
    (_mutate('name = "lab"', 'name = "my lab"'), "$.name", 'name = "my lab"',
     "Expected `str` matching"),
    (_mutate('id = "p3"', f'id = "p3"\nuser = "{BREAKFAST_USER}"'),
     "$.participants[2].user", f'user = "{BREAKFAST_USER}"', "does not fit the task"),
    (_mutate('id = "p2"', 'id = "p1"'), "$.participants[1].id", None,
     "expected unique ids, 'p1' is also $.participants[0].id"),
    (_mutate('id = "p3"', f'id = "{"p" * 40}"').replace('"lab"', f'"{"l" * 40}"')
     .replace('id = "active"', f'id = "{"a" * 30}"'), "$.conditions[2].id", None,
     "would not do"),
    (STUDY.split("[[participants]]")[0], "$.participants", None,
     "missing required field 'participants'"),
    (_mutate("tau = -0.29", "tau = nan"), "$.conditions[1].tau", "tau = nan",
     "expected a finite number, got nan"),
    (_mutate("tau = -0.29", "tau = -inf"), "$.conditions[1].tau", "tau = -inf",
     "expected a finite number, got -inf"),
    (_mutate("tau = -0.29", "tau = 5"), "$.conditions[1].tau", "tau = 5",
     "expected tau at most 0 (the entropy criterion's scores"),
    (_mutate("tau = -0.29", 'tau = "low"'), "$.conditions[1].tau", 'tau = "low"',
     "Expected `float | null`"),
    (_mutate(f'task = "{TASK}"', 'task = "sandwhich"'), "$.task", 'task = "sandwhich"',
     "nor a shipped task (shipped: breakfast/cereals"),
    (_mutate('id = "p3"', 'id = "p3"\nuser = "nobody"'), "$.participants[2].user",
     'user = "nobody"', "nor a shipped user (shipped: "),
    (_mutate('strategy = "A"', 'strategy = "A"\nopening = "  "'), "$.conditions[2].opening",
     'opening = "  "', "Expected `str` matching"),
    (_mutate('strategy = "A"', 'strategy = "A"\nexplain = "no"'), "$.conditions[2].explain",
     'explain = "no"', "Expected `bool`"),
    (_mutate('learner_options = "vocabulary"', 'learner_options = "wide"'),
     "$.conditions[2].learner_options", 'learner_options = "wide"',
     'expected learner_options = "default" | "paper" | "vocabulary" | "review", got \'wide\''),
    (_mutate('demos = 2', f'demos = 2\ntitle = "{"t" * 201}"'), "$.title", "title = ",
     "Expected `str` of length <= 200"),
]


@pytest.mark.parametrize(("text", "field", "line_text", "reason"), MISTAKES,
                         ids=[m[1] + ":" + m[3][:20] for m in MISTAKES])
def test_a_mistake_in_a_study_file_names_file_line_and_field(tmp_path, text, field,
                                                             line_text, reason):
    path = tmp_path / "lab.toml"
    path.write_text(text)
    with pytest.raises(StudyFileError) as info:
        load_study(path)
    error = info.value
    assert error.field == field
    assert reason in error.reason
    if line_text is not None:
        assert error.line == _line(text, line_text)
        assert str(error).startswith(f"{path}:{error.line}: {field}: ")
    elif field.endswith(".id") and "[" in field:  # the table's id line
        table, index = field[2:].split("[")[0], int(field.split("[")[1].split("]")[0])
        ids = [n + 1 for n, line in enumerate(text.splitlines()) if line.startswith("id =")
               and n > _line(text, f"[[{table}]]", index) - 1]
        assert error.line == ids[0]
    else:
        assert str(error).startswith(f"{path}")


def test_a_toml_syntax_error_names_its_line(tmp_path):
    text = _mutate("demos = 2", "demos = = 2")
    with pytest.raises(StudyFileError) as info:
        parse_study(text, path=tmp_path / "lab.toml")
    assert info.value.field == "$"
    assert info.value.line == _line(text, "demos = = 2")
    assert str(info.value).startswith(f"{tmp_path / 'lab.toml'}:{info.value.line}: $: ")


def test_the_command_refuses_a_bad_study_file_in_one_line(tmp_path, capsys):
    path = tmp_path / "lab.toml"
    path.write_text(_mutate('strategy = "A"', 'strategy = "X"'))
    assert cli.main(["study", str(path), "status"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert err[0].startswith(f"taskpref study: error: {path}:")
    assert "$.conditions[2].strategy" in err[0]


# -- 3. progress --------------------------------------------------------------------------


def test_progress_goes_on_where_it_stopped_and_refuses_a_changed_design(tmp_path):
    path = tmp_path / "lab.toml"
    path.write_text(STUDY)
    study = load_study(path)
    progress = Progress.load(tmp_path / "lab.progress.json", study)
    first = progress.next_step()
    assert (first.participant, first.position) == ("p1", 0)
    progress.begin(first, consent="given", note="left-handed")
    again = Progress.load(progress.path, study)
    assert again.next_step() == first  # started, not done: taken up again
    assert again.notes(first) == ["left-handed"]
    again.finish(first, [tmp_path / "r.mcap"])
    later = Progress.load(progress.path, study)
    assert later.next_step().condition == later.steps("p1")[1].condition
    assert later.counts() == (1, 9)
    assert later.next_step("p3").participant == "p3"
    lines = status_lines(study, later)
    assert "progress" in lines[1] and "1 of 9 sessions done" in lines[1]
    assert any(line.strip().startswith("p1") and "[done]" in line and "consent: given" in line
               for line in lines)
    # the design changes mid-study: those who have not begun take their new orders ...
    path.write_text(_mutate('counterbalance = "latin_square"',
                            'counterbalance = "permutations"'))
    changed = load_study(path)
    assert participant_orders(changed)["p2"] != participant_orders(study)["p2"]
    assert participant_orders(changed)["p1"] == participant_orders(study)["p1"]
    assert Progress.load(progress.path, changed).steps("p2")[1].condition == \
        participant_orders(changed)["p2"][1]
    # ... but one who has begun keeps the order begun with, or the study stops
    path.write_text(STUDY.replace('[[conditions]]\nid = "passive"\nstrategy = "P"\n\n', ""))
    with pytest.raises(ValueError, match="p1.*began with the order"):
        Progress.load(progress.path, load_study(path))


def test_a_real_participant_without_consent_starts_nothing(tmp_path, capsys):
    path = tmp_path / "lab.toml"
    path.write_text(STUDY)
    code = cli.main(["study", str(path), "next", "--endpoint", "tcp/127.0.0.1:9",
                     "--out", str(tmp_path / "out")])
    assert code == 2
    assert "participant p1 has not given consent yet: give --consent" in capsys.readouterr().err
    assert not (tmp_path / "out" / "recordings").exists()


# -- 4. export of a recording made before studies ------------------------------------------


def test_a_legacy_recording_exports_a_row_per_action(tmp_path):
    recording = DATA / "legacy-demo.mcap"
    sessions = collect([recording])
    turns, rows = tables(sessions)
    write_tables(tmp_path, turns, rows)
    frame = pd.read_csv(tmp_path / "turns.csv")
    per_session = pd.read_csv(tmp_path / "sessions.csv")
    assert list(frame.columns) == list(TURN_COLUMNS)
    assert list(per_session.columns) == list(SESSION_COLUMNS)
    with open_recording(recording) as rec:
        actions = [m for m in rec.messages({"action"})]
        answers = [m for m in rec.messages({"answer"})]
    assert len(frame) == len(actions) == int(per_session["turns"].sum())
    assert int(per_session["answers"].sum()) == len(answers)
    assert frame["participant"].isna().all()  # no study: no participant
    assert frame["answer"].notna().sum() == len(answers)


def test_a_recording_given_twice_counts_once(tmp_path):
    recording = DATA / "legacy-demo.mcap"
    once, _ = tables(collect([recording]))
    twice, rows = tables(collect([recording, recording]))
    assert twice == once
    assert rows[0]["recordings"] == str(recording)


def test_export_refuses_a_file_that_is_not_a_recording_in_one_line(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording")
    assert cli.main(["export", str(bad), "--out", str(tmp_path / "tables")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"taskpref export: error: {bad}: not an MCAP file (starts with"
                   f" b'not a re'; an MCAP file starts with b'\\x89MCAP0\\r\\n')"]
    assert not (tmp_path / "tables").exists()


def test_a_virtual_person_that_does_not_load_costs_the_kl_only(tmp_path, capsys):
    """A hand-edited SessionMeta: the rows are there, the KL is empty, and the export says
    why (a recording written by the real recorder, on the in-memory bus)."""
    from taskpref.schemas.files import load_task
    from taskpref.schemas.messages import (
        ActionObserved,
        ModelUpdated,
        SessionConfigured,
        SessionMeta,
    )
    from taskpref.services.kit.bus import MemoryBus, MessageWriter
    from taskpref.services.recorder.service import RecorderService, RecordingMetadata

    task = load_task(TASK)
    k = task.k
    bus = MemoryBus()
    path = tmp_path / "edited.mcap"
    writer = MessageWriter(bus, publisher="test")
    key = "taskpref/ed1/s1/{}".format
    with RecorderService(bus, path, RecordingMetadata.collect("ed1", task.name)) as recorder:
        recorder.subscribe()
        writer.send(key("config"), SessionConfigured, "s1", service="learner",
                    config={"strategy": "P"}, config_fingerprint="f", task=task.name,
                    task_fingerprint="g", task_toml=TASK.read_text())
        writer.send(key("meta"), SessionMeta, "s1", study="lab", participant="p1",
                    condition="passive", position=0, condition_order=["passive"],
                    strategy="P", task=task.name, demos=1, consent="virtual", virtual=True,
                    user="odd", user_toml="name = 3", seed=0)
        writer.send(key("action"), ActionObserved, "s1", demo=0, step=0, action="bread")
        writer.send(key("model"), ModelUpdated, "s1", cause="action", demo=0, step=0,
                    actions=list(task.ids), start_alpha=[1.0] * k,
                    transition_alpha=[[1.0] * k] * k, start_mean=[1 / k] * k,
                    transition_mean=[[1 / k] * k] * k, start_entropy=-1.0,
                    row_entropy=[-1.0] * k, total_entropy=-10.0, questions_asked=0)
        recorder.drain()
    assert cli.main(["export", str(path), "--out", str(tmp_path / "tables")]) == 0
    err = capsys.readouterr().err
    assert "session s1: no KL: <user of session s1>: $.name: Expected `str`" in err
    turns = pd.read_csv(tmp_path / "tables" / "turns.csv")
    assert turns[["participant", "action", "entropy_after_turn"]].values.tolist() == [
        ["p1", "bread", -10.0]]
    assert turns["kl_after_turn"].isna().all()
