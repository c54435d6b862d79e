"""A screenshot of the Rerun dashboard after a demo, from Rerun's headless viewer.

    python tools/dev/screenshot_dashboard.py                 # runs `taskpref demo` first
    python tools/dev/screenshot_dashboard.py --page          # a session taught on the page
    python tools/dev/screenshot_dashboard.py out/dashboards/demo-x.rrd --out shot.png

    # a recorded session (e.g. one taught at the terminal): its dashboard, then the shot
    taskpref replay docs/terminal-session.mcap --rrd /tmp/terminal.rrd
    python tools/dev/screenshot_dashboard.py /tmp/terminal.rrd --out terminal.png

Without an .rrd it runs `taskpref demo --session dashboard-screenshot` (seed 0, three
demonstrations, the dashboard saving into a temporary directory), then opens the session's
.rrd in `rerun --headless` and saves what the viewer paints (1920 x 1080, the dashboard's
blueprint, the time cursor at the last step) as a 256-colour PNG (default docs/dashboard.png).

--page teaches a session on the person's page instead (`taskpref up --ui`, the dashboard
saving; headless Chromium pressing the page's buttons through tools/dev/screenshot_ui.py's
PageDriver: three demonstrations in PAGE_DEMOS' orders, each question answered with its
first option), default docs/dashboard-page.png.

Needs a graphics adapter for the headless viewer: a GPU, or Mesa's software Vulkan driver
(Debian/Ubuntu: `apt-get install mesa-vulkan-drivers`).
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from taskpref.tools.run.supervisor import free_port

__all__ = ["main", "screenshot", "demo_rrd"]

SESSION = "dashboard-screenshot"
DEFAULT_OUT = Path("docs/dashboard.png")
PAGE_OUT = Path("docs/dashboard-page.png")
PAGE_SESSION = "page-taught"
PAGE_DEMOS = (["bread", "butter", "ham", "cheese"], ["bread", "mayo", "salami", "lettuce"],
              ["bread", "butter", "cheese", "tomato"])  # each then the end action
LOAD_TIMEOUT_S = 60.0


def demo_rrd(directory: Path) -> Path:
    """Run `taskpref demo` with the dashboard saving into `directory`; its session's .rrd."""
    argv = [sys.executable, "-m", "taskpref.tools.cli", "demo", "--session", SESSION,
            "--seed", "0", "--dashboard", "save", "--dashboard-out", str(directory),
            "--no-record", "--snapshot-dir", str(directory / "snapshots")]
    done = subprocess.run(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    rrd = directory / f"{SESSION}.rrd"
    if done.returncode != 0 or not rrd.is_file():
        raise RuntimeError(f"taskpref demo exited with code {done.returncode} and no {rrd}")
    return rrd


def page_rrd(directory: Path) -> Path:
    """Teach PAGE_DEMOS on the page of `taskpref up --ui`, the dashboard saving into
    `directory`; the session's .rrd once up has stopped."""
    import signal

    from taskpref.tools.dev.screenshot_ui import PageDriver, browser, first_answer

    port = free_port()
    argv = [sys.executable, "-m", "taskpref.tools.cli", "up", "--ui", "--ui-port", str(port),
            "--endpoint", f"tcp/127.0.0.1:{free_port()}", "--robot", "dashboard-page",
            "--session", PAGE_SESSION, "--demos", str(len(PAGE_DEMOS)), "--no-record",
            "--dashboard", "save", "--dashboard-out", str(directory),
            "--snapshot-dir", str(directory / "snapshots"), "--seed", "0"]
    up = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
    try:
        with browser() as chromium:
            driver = PageDriver(chromium.new_page(viewport={"width": 1024, "height": 768}))
            driver.open(f"http://127.0.0.1:{port}/")
            for demo in PAGE_DEMOS:
                driver.start()
                for action in demo:
                    driver.act_and_answer(action, first_answer)
                driver.end()
            driver.wait_phase("finished")
    finally:
        up.send_signal(signal.SIGINT)
        try:
            up.wait(30)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
    rrd = directory / f"{PAGE_SESSION}.rrd"
    if not rrd.is_file():
        raise RuntimeError(f"taskpref up --ui exited with code {up.returncode} and no {rrd}")
    return rrd


def screenshot(rrd: Path, out: Path) -> None:
    """Open `rrd` in a headless viewer and save its whole window as `out`."""
    from rerun.experimental import ViewerClient
    from taskpref.services.dashboard.panels import STEP
    from taskpref.services.dashboard.viewers import rerun_program

    if not rrd.is_file():
        raise ValueError(f"{rrd}: no such file")
    out.parent.mkdir(parents=True, exist_ok=True)
    with ViewerClient.spawn(headless=True, port=free_port(), hide_welcome_screen=True,
                            executable_path=rerun_program()) as viewer:
        viewer.open(str(rrd.resolve()))
        deadline = time.monotonic() + LOAD_TIMEOUT_S
        while viewer.get_state().loading:  # `open` waits ten seconds at most
            if time.monotonic() > deadline:
                raise RuntimeError(f"the headless viewer did not load {rrd} in"
                                   f" {LOAD_TIMEOUT_S:.0f} s")
            time.sleep(0.2)  # polling the viewer's own "still loading" list
        viewer.set_time(STEP, play_state="following")  # the cursor at the last step
        viewer.take_screenshot()  # a first frame lays out the tables' columns
        with tempfile.TemporaryDirectory() as tmp:
            painted = Path(tmp) / "painted.png"
            viewer.save_screenshot(str(painted))  # blocks until painted and written
            viewer.quit()
            _compact(painted, out)


def _compact(painted: Path, out: Path) -> None:
    """A 256-colour PNG: a quarter of the size, the same picture (flat colours, text)."""
    from PIL import Image

    with Image.open(painted) as image:
        image.convert("RGB").quantize(256).save(out, optimize=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python tools/dev/screenshot_dashboard.py",
                                     description=__doc__.split("\n\n")[0])
    parser.add_argument("rrd", type=Path, nargs="?", default=None,
                        help="a dashboard recording (default: run `taskpref demo` for one)")
    parser.add_argument("--page", action="store_true",
                        help="a session taught on the page (default --out " f"{PAGE_OUT})")
    parser.add_argument("--out", type=Path, default=None,
                        help=f"the PNG (default {DEFAULT_OUT})")
    args = parser.parse_args(argv)
    args.out = args.out or (PAGE_OUT if args.page else DEFAULT_OUT)
    try:
        with tempfile.TemporaryDirectory(prefix="taskpref-dashboard-") as tmp:
            make = page_rrd if args.page else demo_rrd
            rrd = args.rrd if args.rrd is not None else make(Path(tmp))
            screenshot(rrd, args.out)
    except (RuntimeError, ValueError) as exc:
        print(f"screenshot_dashboard: error: {exc}", file=sys.stderr)
        return 2
    print(f"screenshot_dashboard: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
