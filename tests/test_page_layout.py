"""The person's page from a phone to a landscape tablet, in a real headless Chromium.

A router, the learner and `taskpref ui` run as processes on free loopback ports; three pages
are open on the same session at once, a phone's (390 x 844), an upright tablet's (768 x
1024) and a landscape tablet's (1024 x 768), and the landscape one is taught on. In every
state a person meets (before a demonstration, choosing the next action with "That was a
mistake" offered, a question, "What have you learned?"), on every page: nothing reaches out
of the window sideways (the page does not scroll sideways, every button shown lies within
the window's width, the robot's line stays in its box), every action's button is shown and
every button is at least 64 px high; and the page lets itself be zoomed.
"""

from __future__ import annotations

from helpers import free_port, robot_name
from system_support import TASK_PATH, System
from taskpref.tools.dev.screenshot_ui import PageDriver, browser, first_answer

SIZES = {"phone": (390, 844), "portrait": (768, 1024), "landscape": (1024, 768)}
NARROWEST = (360, 740)


def _off_screen(page) -> list[str]:
    """What reaches out of the window sideways, or overflows its box; every action button
    that is not shown whole."""
    return page.evaluate("""() => {
        const bad = [], w = window.innerWidth;
        if (document.documentElement.scrollWidth > w) bad.push("the page scrolls sideways");
        for (const b of document.querySelectorAll("button")) {
            const r = b.getBoundingClientRect();
            if (r.width === 0 || r.height === 0) continue;
            if (r.left < 0 || r.right > w + 0.5) bad.push(`${b.textContent.trim()} off-screen`);
            if (b.scrollWidth > b.clientWidth + 1) bad.push(`${b.textContent.trim()} cut`);
        }
        for (const el of document.querySelectorAll("#said, #earlier li, #question, #done")) {
            if (el.scrollWidth > el.clientWidth + 1) bad.push(`${el.id || "a line"} overflows`);
        }
        if (document.body.dataset.phase === "demonstrating") {
            for (const b of document.querySelectorAll("#actions button")) {
                const r = b.getBoundingClientRect();
                if (r.width === 0 || r.height === 0) bad.push(`${b.textContent} not shown`);
            }
        }
        return bad;
    }""")


def _check(pages: dict, what: str) -> None:
    for name, (page, driver) in pages.items():
        assert driver.too_small_to_touch() == [], (name, what)
        assert _off_screen(page) == [], (name, what)


def test_the_page_fits_phones_and_tablets_in_every_state(tmp_path, request):
    robot = robot_name(request)
    port = free_port()
    with System(f"tcp/127.0.0.1:{free_port()}", robot, tmp_path) as s, browser() as chromium:
        s.start_router()
        s.start_learner(tmp_path / "snapshots", 0, "--strategy", "A")
        ui = s.start("ui", ["ui", *s.connect_args(), "--task", str(TASK_PATH), "--session",
                            "layout", "--demos", "2", "--no-speech", "--ui-port", str(port)])
        s.wait_alive("ui", ui)
        pages = {}
        for name, (width, height) in {**SIZES, "narrowest": NARROWEST}.items():
            page = chromium.new_page(viewport={"width": width, "height": height})
            driver = PageDriver(page)
            driver.open(f"http://127.0.0.1:{port}/")
            pages[name] = (page, driver)
        viewport = pages["phone"][0].get_attribute('meta[name="viewport"]', "content")
        assert "user-scalable=no" not in viewport and "maximum-scale" not in viewport

        page, driver = pages["landscape"]

        def everywhere(phase: str, condition: str = "true") -> None:
            for _, d in pages.values():
                d.wait_for(f"window.taskprefState.phase === arg && ({condition})", phase)

        everywhere("ready")
        _check(pages, "ready")
        driver.start()
        state = driver.act("bread")
        asked = state["phase"] == "question"
        if asked:
            everywhere("question")
            _check(pages, "a question")
            while state["phase"] == "question":
                state = driver.answer(first_answer)
        everywhere("demonstrating", "window.taskprefState.can_undo")
        _check(pages, "the next action, with That was a mistake")
        for name, (p, _) in pages.items():
            shown = p.locator("#actions button").count()
            assert shown == 8, (name, shown)  # every action but the end action, which is #end
            assert p.is_visible("[data-undo]"), name
        driver.explain()
        pages["phone"][1].explain()
        _check(pages, "What have you learned? on the phone and the landscape tablet")
        assert asked, "the robot asked nothing after bread: no question was laid out"
