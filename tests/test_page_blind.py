"""A study condition on the page, in a real headless Chromium: nothing on the page tells the
participant the condition, and the page says what the study file says.

`taskpref study FILE next --ui` runs each condition of one participant as a system of its
own (router, recorder, learner, and `taskpref ui` as processes on free loopback ports, a
robot name of the test's own). For each condition the whole DOM (its markup, the window's
title and the state the page holds) is searched for the study's, the participant's, the
condition's and the session's ids while the participant teaches a demonstration; the title
is the study's, the robot's opening line is the condition's (the passive condition's
promises no questions), and "What have you learned?" is offered exactly where the study
file says so.
"""

from __future__ import annotations

import re

from helpers import free_port, robot_name
from system_support import TASK_PATH, System
from taskpref.services.ui.texts import ASKING_OPENING, SHOWING_OPENING
from taskpref.tools.dev.screenshot_ui import PageDriver, browser, first_answer

TITLE = "Help the kitchen robot"
DEMO = ["bread", "butter", "ham", "cheese", "serve"]
STUDY = f"""name = "blind"
title = "{TITLE}"
task = "{TASK_PATH}"
demos = 1

[[conditions]]
id = "passive"
strategy = "P"
explain = false

[[conditions]]
id = "active"
strategy = "A"

[[participants]]
id = "p07"
"""
IDS = ["blind", "p07", "passive", "active"]


def _everything_shown(page) -> str:
    """The page's markup, its window title and the state it holds, as one text."""
    return page.evaluate("""() => [document.documentElement.outerHTML, document.title,
                                    JSON.stringify(window.taskprefState)].join("\\n")""")


def _ids_in(text: str, ids: list[str]) -> list[str]:
    return [i for i in ids if re.search(rf"(?<![\\w-]){re.escape(i)}(?![\\w-])", text)]


def test_a_study_condition_on_the_page_shows_no_ids_and_follows_the_study_file(tmp_path,
                                                                              request):
    study = tmp_path / "blind.toml"
    study.write_text(STUDY)
    robot = robot_name(request)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    port = free_port()
    seen = {}
    with System(endpoint, robot, tmp_path) as system, browser() as chromium:
        for n in range(2):
            runner = system.start(f"study-{n}", [
                "study", str(study), "next", "--ui", "--ui-port", str(port), "--consent",
                "--robot", robot, "--endpoint", endpoint, "--dashboard", "none",
                "--out", str(tmp_path / "out")])
            page = chromium.new_page(viewport={"width": 1024, "height": 768})
            driver = PageDriver(page)
            driver.open(f"http://127.0.0.1:{port}/")
            driver.wait_phase("ready")
            shown = [_everything_shown(page)]
            explain_offered = page.is_visible("#explain")
            opening = page.inner_text("#said")
            title = (page.title(), page.inner_text("#title"))
            driver.start()
            for n, action in enumerate(DEMO):
                driver.act_and_answer(action, first_answer)
                if n == 0 and explain_offered:  # mid-demonstration: the study stops at its end
                    assert driver.explain(), "the offered summary said nothing"
                    shown.append(_everything_shown(page))
                    driver.close_summary()
                shown.append(_everything_shown(page))
            assert runner.wait(180) == 0, runner.tail()
            driver.wait_phase("done")  # the study stopped the system: the last state
            shown.append(_everything_shown(page))
            session = next(line for line in runner.output().splitlines()
                           if "(session blind-p07-" in line)
            condition = re.search(r"\(session blind-p07-(\w+)\)", session).group(1)
            ids = [*IDS, f"blind-p07-{condition}", robot]
            assert [(k, _ids_in(text, ids)) for k, text in enumerate(shown)
                    if _ids_in(text, ids)] == []
            seen[condition] = (explain_offered, opening, title, len(driver.answers))
            page.close()
    assert set(seen) == {"passive", "active"}
    assert seen["passive"][:3] == (False, SHOWING_OPENING, (TITLE, TITLE))
    assert seen["active"][:3] == (True, ASKING_OPENING, (TITLE, TITLE))
    assert seen["passive"][3] == 0 and seen["active"][3] > 0  # as each opening promised
