"""Screenshots of the person's page, from a real browser on a running system.

    python tools/dev/screenshot_ui.py             # docs/ui-{start,question,undo,summary}.png
    python tools/dev/screenshot_ui.py --layouts   # and docs/ui-phone-*.png, ui-portrait-*.png
    python tools/dev/screenshot_ui.py --out-dir /tmp/shots --width 1280 --height 800

Runs `taskpref up --ui` (its own free ports, a temporary snapshot directory, no recording,
no dashboard), opens the page in headless Chromium (Debian's /usr/bin/chromium, driven by
Playwright) at 1024 x 768, and saves the page before the first demonstration, at the
robot's first question, after an action with "That was a mistake" offered, and with "What
have you learned?" open after one demonstration. --layouts: the same on a phone (390 x 844,
ui-phone-*.png) and a tablet held upright (768 x 1024, ui-portrait-*.png).
Needs the `playwright` package (the test extras: `pip install -e '.[test]'`) and a
Chromium; Playwright's own browser download is not used.

`PageDriver` presses the page's buttons as a person would and waits for the page to show
the result; tests/test_ui.py uses it too.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from taskpref.tools.run.supervisor import free_port

__all__ = ["CHROMIUM", "CHROMIUM_ARGS", "browser", "PageDriver", "main"]

CHROMIUM = "/usr/bin/chromium"
# No network beyond loopback here: nothing in the background, no QUIC, no first-run calls.
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync"]
TABLET = (1024, 768)
LAYOUTS = {"": TABLET, "phone-": (390, 844), "portrait-": (768, 1024)}  # file prefix: size
WAIT_MS = 60_000  # a press to the page showing its result, on a loaded machine
SESSION = "ui-screenshot"
DEMO = ["bread", "butter", "ham", "cheese"]  # then the end action


@contextmanager
def browser(executable: str = CHROMIUM) -> Iterator:
    """A headless Chromium (Playwright's Browser), closed on exit."""
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise RuntimeError("the playwright package is missing: pip install -e '.[test]'"
                           ) from None
    if not Path(executable).is_file():
        raise RuntimeError(f"{executable}: no Chromium there (Debian: apt-get install"
                           " chromium)")
    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


class PageDriver:
    """A person at the page: presses a button, then waits until the page shows what the
    press led to (never a sleep). `state()` is the state the page shows now."""

    def __init__(self, page, timeout_ms: int = WAIT_MS):
        self.page = page
        self.timeout_ms = timeout_ms
        self.questions: list[dict] = []  # every question shown: {"id", "text", "options"}
        self.answers: list[tuple[str, str]] = []  # (question_id, answer) pressed

    def open(self, url: str, timeout_s: float = 60.0) -> None:
        """Load the page (retrying while the server is not up yet) and wait for its state."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                self.page.goto(url)
                break
            except Exception:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)  # the server is starting: nothing to be notified by
        self.wait_for("window.taskprefState && document.body.dataset.connected === 'true'")

    def state(self) -> dict:
        return self.page.evaluate("window.taskprefState")

    def phase(self) -> str:
        return self.state()["phase"]

    def wait_for(self, condition: str, arg=None) -> None:
        self.page.wait_for_function(f"(arg) => {condition}", arg=arg, timeout=self.timeout_ms)

    def wait_phase(self, *phases: str) -> dict:
        self.wait_for("arg.includes(window.taskprefState.phase)", list(phases))
        return self.state()

    def start(self) -> None:
        demo = self.wait_phase("ready")["demo"]
        self.page.click("#start")
        self.wait_for("window.taskprefState.phase === 'demonstrating'"
                      " && window.taskprefState.demo === arg", demo)

    def act(self, action: str) -> dict:
        """Press the action's button (or, for the end action, the end button); the state
        once the learner's turn is over or its question is shown."""
        s = self.wait_phase("demonstrating")
        end = s["end_action"]
        selector = "#end" if end and end["id"] == action else f'#actions [data-action="{action}"]'
        self.page.click(selector)
        return self._moved_on(s)

    def end(self) -> dict:
        s = self.wait_phase("demonstrating")
        self.page.click("#end")
        return self._moved_on(s)

    def answer(self, choose) -> dict:
        """Answer the question on the page with choose(question) -> answer id."""
        s = self.wait_phase("question")
        q = s["question"]
        answer = choose(q)
        self.questions.append(q)
        self.page.click(f'#answers [data-answer="{answer}"]')
        self.answers.append((q["id"], answer))
        self.wait_for("(window.taskprefState.question || {}).id !== arg"
                      " && window.taskprefState.phase !== 'thinking'", q["id"])
        return self.state()

    def act_and_answer(self, action: str, choose) -> dict:
        """An action, then its question answered if the robot asks one."""
        s = self.act(action)
        while s["phase"] == "question":
            s = self.answer(choose)
        return s

    def undo(self) -> dict:
        """Press "That was a mistake" (shown with a question or between actions); the state
        once the robot has taken the action back and waits for the next one."""
        before = self.state()["retracted"]
        self.page.click("[data-undo]:visible")
        self.wait_for("window.taskprefState.retracted > arg"
                      " && window.taskprefState.phase === 'demonstrating'", before)
        return self.state()

    def explain(self) -> list[str]:
        """Press "What have you learned?"; the lines the page shows."""
        before = self.state()["summaries"]
        self.page.click("#explain")
        self.wait_for("window.taskprefState.summaries > arg"
                      " && document.querySelector('#asking').hidden", before)
        return self.page.locator("#learned li").all_inner_texts()

    def too_small_to_touch(self, min_px: int = 64) -> list[str]:
        """The visible buttons lower than min_px, or reaching out of the window, and the
        page itself if it scrolls sideways: what a finger on a tablet would miss."""
        return self.page.evaluate("""(min) => {
            const bad = [];
            for (const b of document.querySelectorAll("button")) {
                const r = b.getBoundingClientRect();
                if (r.width === 0 || r.height === 0) continue;  // not shown
                if (r.height < min || r.left < 0 || r.right > window.innerWidth)
                    bad.push(`${b.textContent.trim()}: ${r.width | 0} x ${r.height | 0}`);
            }
            if (document.documentElement.scrollWidth > window.innerWidth) bad.push("the page");
            return bad;
        }""", min_px)

    def close_summary(self) -> None:
        self.page.click("#close")

    def _moved_on(self, before: dict) -> dict:
        self.wait_for("(t => t.phase !== 'thinking' && (t.demo !== arg.demo"
                      " || t.step !== arg.step))(window.taskprefState)",
                      {"demo": before["demo"], "step": before["step"]})
        return self.state()


def first_answer(question: dict) -> str:
    """The first answer offered that is not "I don't know"."""
    return next(o["answer"] for o in question["options"] if o["answer"] != "dont_know")


def _up(directory: Path, port: int) -> subprocess.Popen:
    argv = [sys.executable, "-m", "taskpref.tools.cli", "up", "--ui", "--ui-port", str(port),
            "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--robot", "screenshot",
            "--session", SESSION, "--demos", "2", "--no-record", "--dashboard", "none",
            "--snapshot-dir", str(directory / "snapshots"), "--seed", "0"]
    return subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)


def screenshots(out_dir: Path, size: tuple[int, int] = TABLET, prefix: str = "") -> list[Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    shots = {name: out_dir / f"ui-{prefix}{name}.png"
             for name in ("start", "question", "undo", "summary")}
    port = free_port()
    with tempfile.TemporaryDirectory(prefix="taskpref-ui-") as tmp:
        up = _up(Path(tmp), port)
        try:
            with browser() as chromium:
                page = chromium.new_page(viewport={"width": size[0], "height": size[1]})
                driver = PageDriver(page)
                driver.open(f"http://127.0.0.1:{port}/")
                driver.wait_phase("ready")
                page.screenshot(path=shots["start"])
                driver.start()
                asked = undo_shown = False
                for action in DEMO:
                    s = driver.act(action)
                    if s["phase"] == "question" and not asked:
                        asked = True
                        page.screenshot(path=shots["question"])
                    while s["phase"] == "question":
                        s = driver.answer(first_answer)
                    if s["can_undo"] and not undo_shown:
                        undo_shown = True
                        page.screenshot(path=shots["undo"])
                driver.end()
                driver.explain()
                page.screenshot(path=shots["summary"])
                if not asked:
                    raise RuntimeError(f"the robot asked nothing in {DEMO}: no question shot")
        finally:
            up.send_signal(signal.SIGINT)
            try:
                up.wait(30)
            except subprocess.TimeoutExpired:
                up.kill()
                up.wait()
    return list(shots.values())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/dev/screenshot_ui.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("--out-dir", type=Path, default=Path("docs"))
    parser.add_argument("--width", type=int, default=TABLET[0])
    parser.add_argument("--height", type=int, default=TABLET[1])
    parser.add_argument("--layouts", action="store_true",
                        help="also a phone's (390 x 844) and an upright tablet's (768 x 1024)")
    args = parser.parse_args(argv)
    started = time.monotonic()
    sizes = dict(LAYOUTS) if args.layouts else {"": (args.width, args.height)}
    for prefix, size in sizes.items():
        for path in screenshots(args.out_dir, size, prefix):
            print(path)
    print(f"({time.monotonic() - started:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
