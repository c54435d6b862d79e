"""`taskpref prior fit`: a population prior fitted to recorded people, written into a task
file's [population] section, read back by the learner (docs/learning.md).

From the Breakfast orders of one activity and from MCAP recordings written by the system's
recorder (a learner service and the recorder on one in-process bus): the prior in the
written file is the core's fit bit for bit; the live learner (`taskpref demo` with the
file, real processes) starts from it, and the recording relearns identically (the task file
with its prior is in SessionConfigured). A bad value in the section is one error naming the
file, the line and the field; an existing -o is not overwritten without --force.
"""

from __future__ import annotations

import msgspec
import numpy as np
import pytest
from helpers import free_endpoint
from system_support import USER_PATH, Proc
from taskpref.schemas import keys
from taskpref.schemas.file_errors import FileFormatError
from taskpref.schemas.files import default_task_path, load_task, load_user, parse_task
from taskpref.schemas.messages import ActionObserved, ActionRetracted, ModelUpdated
from taskpref.schemas.shipped import TASKS, USERS
from taskpref.services.core.population import fit_population_prior
from taskpref.services.kit.bus import MemoryBus
from taskpref.services.recorder.service import RecorderService, RecordingMetadata
from taskpref.tools.cli import main as cli
from taskpref.tools.recordings.recording import open_recording
from test_learner_service import ROBOT, TASK, Rig

SESSIONS = {  # session -> its finished demonstrations (action ids, as the capture sends them)
    "p1": [["bread", "butter", "ham", "cheese", "bread", "serve"],
           ["bread", "butter", "ham", "bread", "serve"]],
    "p2": [["bread", "mayo", "salami", "lettuce", "bread", "serve"],
           ["bread", "mayo", "salami", "bread", "serve"]],
    "p3": [["bread", "butter", "cheese", "tomato", "bread", "serve"],
           ["bread", "butter", "cheese", "bread", "serve"]],
}


def _assert_same_prior(a, b) -> None:
    assert np.array_equal(a.start_prior, b.start_prior)
    assert np.array_equal(a.transition_prior, b.transition_prior)


def _record(path, *, stray: str | None = None) -> None:
    """Three people's sessions of two demonstrations; p2's first demonstration has an action
    taken back, p3 a third demonstration never ended; `stray`: an action not of the task."""
    bus = MemoryBus()
    with RecorderService(bus, path, RecordingMetadata.collect(ROBOT, TASK.name)) as recorder:
        recorder.subscribe()
        rig = Rig(bus=bus, strategy="P")
        rig.service.task_toml = default_task_path().read_text()  # as `taskpref learner` does
        for session, demos in SESSIONS.items():
            for d, demo in enumerate(demos):
                rig.demo(session, d)
                for step, action in enumerate(demo):
                    if session == "p2" and d == 0 and step == 2:
                        rig.act(session, d, step, "ham")
                        rig.capture.send(rig.key(session, "action"), ActionRetracted, session,
                                         demo=d, step=step, action="ham")
                        rig.drain()
                    rig.act(session, d, step, action)
                rig.demo(session, d, ends=True)
        rig.demo("p3", 2)
        rig.act("p3", 2, 0, "bread")
        if stray is not None:
            rig.capture.send(rig.key("p1", "action"), ActionObserved, "p1", demo=1, step=5,
                             action=stray)
            rig.drain()
        recorder.drain()


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    path = tmp_path_factory.mktemp("prior") / "three.mcap"
    _record(path)
    return path


def test_a_prior_fitted_from_breakfast_orders_is_the_core_s_fit(tmp_path, capsys):
    out = tmp_path / "tea.toml"
    assert cli(["prior", "fit", "breakfast/tea", "-o", str(out), "--quiet"]) == 0
    stdout = capsys.readouterr().out
    task = load_task(TASKS.path("breakfast/tea"))
    user = load_user(USERS.path("breakfast/tea"), task)
    people = [[user.recorded(task, i)] for i in range(len(user.people))]
    expected = fit_population_prior(task, people)
    written = load_task(out)
    _assert_same_prior(written, expected.task)
    assert not np.array_equal(written.start_prior, task.start_prior)
    assert f"{len(people)} people, {len(people)} demonstrations" in stdout
    per_demo = f"{expected.held_out / len(people):.3f} fitted, {expected.plain / len(people):.3f}"
    assert per_demo in stdout and expected.held_out > expected.plain
    # the plain task is still there: read without its prior, and fitted again from it
    _assert_same_prior(load_task(out, population=False), task)
    again = tmp_path / "again.toml"
    assert cli(["prior", "fit", "breakfast/tea", "--task", str(out), "-o", str(again),
                "--quiet"]) == 0
    _assert_same_prior(load_task(again), expected.task)
    assert again.read_text().count("[population]") == 1


def test_a_prior_fitted_from_recordings_counts_each_session_as_a_person(recorded, tmp_path,
                                                                        capsys):
    out = tmp_path / "sandwich.toml"
    assert cli(["prior", "fit", str(recorded), "-o", str(out), "--quiet"]) == 0  # its own task
    captured = capsys.readouterr()
    assert "3 people, 6 demonstrations" in captured.out
    assert "session p3: 1 unfinished demonstration(s) left out" in captured.err
    people = [[[TASK.index(a) for a in demo] for demo in demos] for demos in SESSIONS.values()]
    expected = fit_population_prior(TASK, people)
    _assert_same_prior(load_task(out), expected.task)
    text = out.read_text()
    assert f'fitted_from = ["{recorded}"]' in text and "people = 3" in text


def test_an_action_not_of_the_task_is_named_with_its_file_session_and_step(tmp_path, capsys):
    path = tmp_path / "stray.mcap"
    _record(path, stray="toast")
    out = tmp_path / "out.toml"
    assert cli(["prior", "fit", str(path), "-o", str(out), "--task", "sandwich"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert f"{path}: session p1, demonstration 1, step 5: unknown action 'toast'" in err
    assert not out.exists()


def test_an_existing_output_is_not_overwritten_without_force(recorded, tmp_path, capsys):
    out = tmp_path / "mine.toml"
    out.write_text("mine\n")
    assert cli(["prior", "fit", str(recorded), "-o", str(out)]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert f"{out}: exists; give --force" in err and out.read_text() == "mine\n"
    assert cli(["prior", "fit", str(recorded), "-o", str(out), "--force", "--quiet"]) == 0
    assert "[population]" in out.read_text()


@pytest.mark.parametrize("edit, field, reason", [
    ("frequencies = { bread = 1.0 }", "$.population.start.frequencies.bread",
     "Expected `float` <= 1.0, got 1.5"),
    ("people = 3", "$.population.people", "Expected `int` >= 2, got 1"),
    ("[population.transitions.ham]", "$.population.transitions.hma",
     "unknown action 'hma'"),
])
def test_a_bad_population_value_names_file_line_and_field(recorded, tmp_path, capsys, edit,
                                                          field, reason):
    good = tmp_path / "good.toml"
    assert cli(["prior", "fit", str(recorded), "-o", str(good), "--quiet"]) == 0
    capsys.readouterr()
    bad_edit = {"frequencies = { bread = 1.0 }": "frequencies = { bread = 1.5 }",
                "people = 3": "people = 1",
                "[population.transitions.ham]": "[population.transitions.hma]"}[edit]
    lines = good.read_text().splitlines()
    n = lines.index(edit)  # the first: [population.start] comes first
    lines[n] = bad_edit
    bad = tmp_path / "bad.toml"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError) as info:
        load_task(bad)
    assert info.value.line == n + 1 and info.value.field == field
    assert str(info.value).startswith(f"{bad}:{n + 1}: {field}: ") and reason in str(info.value)
    # the same one line from a command that reads the task
    assert cli(["prior", "fit", str(recorded), "--task", str(bad), "-o",
                str(tmp_path / "x.toml")]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert err.endswith(str(info.value))


def test_frequencies_that_do_not_sum_to_one_are_refused():
    text = default_task_path().read_text() + (
        "\n[population]\nfitted_from = [\"x\"]\nfitted_at = 2026-12-22T12:00:00Z\npeople = 2\n"
        "demonstrations = 2\nheld_out_log_likelihood = -3.0\nplain_log_likelihood = -4.0\n"
        "strengths = [0.0, 1.0]\n[population.start]\nstrength = 1.0\n"
        "frequencies = { bread = 0.5, butter = 0.25 }\n")
    with pytest.raises(FileFormatError, match=r"^t.toml:\d+: \$\.population\.start\.frequencies:"
                       r" expected frequencies summing to 1, got 0.75$"):
        parse_task(text, path="t.toml")


def test_the_live_learner_starts_from_the_fitted_prior_and_relearns_it_exactly(
        recorded, tmp_path, capsys):
    fitted = tmp_path / "fitted.toml"
    assert cli(["prior", "fit", str(recorded), "-o", str(fitted), "--quiet"]) == 0
    task = load_task(fitted)
    out = tmp_path / "demo.mcap"
    proc = Proc("demo", ["demo", "--endpoint", free_endpoint(), "--robot", "prior-fit",
                         "--session", "fitted", "--demos", "2", "--seed", "4", "--task",
                         str(fitted), "--record", str(out), "--snapshot-dir",
                         str(tmp_path / "snapshots"), "--user", str(USER_PATH),
                         "--dashboard", "none"], tmp_path / "demo.log")
    try:
        assert proc.wait(120) == 0, proc.tail()
    finally:
        proc.stop()
    with open_recording(out) as rec:
        messages = list(rec.messages({"config", "model", "action"}))
    (config,) = [keys.decoder_for("config").decode(m.payload) for m in messages
                 if m.channel == "config"]
    assert config.task_toml == fitted.read_text()
    model = next(msgspec.json.decode(m.payload, type=ModelUpdated) for m in messages
                 if m.channel == "model")
    first = next(keys.decoder_for("action").decode(m.payload) for m in messages
                 if m.channel == "action")
    # the first update counts the first action on the fitted prior
    assert (model.cause, model.demo, model.step) == ("action", 0, 0)
    assert np.array_equal(model.start_alpha,
                          task.start_prior + np.eye(task.k)[task.index(first.action)])
    assert np.array_equal(model.transition_alpha, task.transition_prior)
    assert not np.array_equal(task.start_prior, load_task(fitted, population=False).start_prior)
    capsys.readouterr()
    assert cli(["replay", str(out), "--relearn"]) == 0
    stdout = capsys.readouterr().out
    assert "session fitted:" in stdout and "identical" in stdout


def test_a_folder_gives_its_files_of_the_task_and_a_named_file_of_another_is_an_error(
        recorded, tmp_path, capsys):
    folder = tmp_path / "people"
    folder.mkdir()
    (folder / "three.mcap").write_bytes(recorded.read_bytes())
    (folder / "tea.toml").write_bytes(USERS.path("breakfast/tea").read_bytes())
    out = tmp_path / "out.toml"
    assert cli(["prior", "fit", str(folder), "-o", str(out), "--task", "sandwich",
                "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "3 people, 6 demonstrations" in captured.out
    assert f"{folder / 'tea.toml'}: a dataset of another task" in captured.err
    assert cli(["prior", "fit", str(recorded), "-o", str(out), "--force", "--task",
                "breakfast/tea"]) == 2
    (err,) = capsys.readouterr().err.strip().splitlines()
    assert f"{recorded}: session p1: a session of task 'sandwich', expected 'breakfast-tea'" in err
