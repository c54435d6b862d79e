"""Serve the person's touchscreen page: demonstrate by pressing buttons, answer the robot.

    taskpref ui --session study-1                 # http://127.0.0.1:8080/ on this host
    taskpref ui --session study-1 --demos 5 --ui-bind 0.0.0.0 --ui-port 8000

The page takes the place of `taskpref capture --source terminal` and `taskpref dialogue
--answerer terminal`: this process runs the capture of the session and the dialogue (its
voice included), fed by the page. Run no other dialogue for the robot. Started again with
the same options after a crash, it continues the session where the learner has it, and an
open page reconnects by itself. Runs until Ctrl-C (the page stays up after the session).

Beyond loopback the page needs a token (access.py): the one in TASKPREF_UI_TOKEN (kept
across restarts: `taskpref up --ui` sets it for its page's process), else a new one; the
log line at start prints the address to open, `http://HOST:PORT/?token=...`.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import threading
import time
from contextlib import ExitStack
from dataclasses import dataclass
from typing import TYPE_CHECKING

from taskpref.schemas.keys import alive_key, check_name, rpc_key
from taskpref.schemas.shipped import default_task_path, task_file
from taskpref.schemas.topology import DIALOGUE
from taskpref.schemas.topology import PAGE as SERVICE
from taskpref.services.dialogue import add_speech_arguments

from .access import PageAccess, page_token, page_url
from .texts import ASKING_OPENING, DEFAULT_TITLE, PageTexts

if TYPE_CHECKING:  # the capture, the dialogue, the page's server and the bus: when it runs
    from taskpref.services.capture import CaptureConfig
    from taskpref.services.dialogue import DialogueConfig
    from taskpref.services.kit.bus import Bus
    from taskpref.services.kit.process import Plan

    from .server import PageServer
    from .sources import WebAnswerer
    from .teaching import Teaching

__all__ = ["add_arguments", "add_page_arguments", "run", "UiConfig", "config_from_args",
           "default_session", "build_teaching", "plan", "another_dialogue", "DEFAULT_PORT"]

log = logging.getLogger(__name__)

DEFAULT_PORT = 8080
FAREWELL_S = 3.0  # at the end, how long the open pages are given to show the last state


def default_session() -> str:
    return time.strftime("ui-%Y%m%d-%H%M%S")


def add_page_arguments(g: argparse._ArgumentGroup) -> None:
    """--ui-bind, --ui-port and the page's words (shared with `taskpref up --ui`)."""
    g.add_argument("--ui-bind", default="127.0.0.1",
                   help="address the page is served on (default 127.0.0.1; 0.0.0.0 opens it"
                        " to other hosts, e.g. a tablet, with a token: the address to open is"
                        " logged at start, the token from TASKPREF_UI_TOKEN or made then)")
    g.add_argument("--ui-port", type=int, default=DEFAULT_PORT,
                   help=f"port of the page (default {DEFAULT_PORT}; 0: a free one, logged)")
    g.add_argument("--title", default=DEFAULT_TITLE,
                   help=f"the page's title (default \"{DEFAULT_TITLE}\"); the page shows no"
                        " session or condition id")
    g.add_argument("--opening", default=None,
                   help=f"the robot's opening line (default \"{ASKING_OPENING}\"; `up --ui`"
                        " with --strategy P: one that promises no questions)")
    g.add_argument("--no-explain", dest="explain", action="store_false",
                   help="offer no \"What have you learned?\" on the page")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    add_zenoh_arguments(parser, role=SERVICE)
    g = parser.add_argument_group("page")
    g.add_argument("--session", default=None,
                   help="session name (default ui-<date>-<time>, logged at start; give it"
                        " again to continue a session)")
    g.add_argument("--task", type=task_file, default=default_task_path(),
                   help="task file or shipped task name (default sandwich)")
    g.add_argument("--demos", type=int, default=3, help="demonstrations in the session")
    add_page_arguments(g)
    g.add_argument("--peer-timeout", type=float, default=0.0,
                   help="seconds to wait for the learner; 0 (default): until it comes")
    add_speech_arguments(parser)


@dataclass(frozen=True)
class UiConfig:
    """Validated once, at construction (the capture's and the dialogue's own checks too)."""

    capture: CaptureConfig
    dialogue: DialogueConfig
    texts: PageTexts = PageTexts()
    bind: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    token: str | None = None  # needed beyond loopback (access.py)

    def __post_init__(self):
        if not 0 <= self.port <= 65535:
            raise ValueError(f"--ui-port {self.port}: must be 0-65535")
        if not self.bind.strip():
            raise ValueError("--ui-bind must not be empty")
        PageAccess(self.bind, self.token)  # a token where one is needed, long enough

    @property
    def access(self) -> PageAccess:
        return PageAccess(self.bind, self.token)


def config_from_args(args: argparse.Namespace, robot: str) -> UiConfig:
    from taskpref.schemas.files import load_task
    from taskpref.services.capture import CaptureConfig
    from taskpref.services.dialogue import DialogueConfig, speech_from_args

    task = load_task(args.task)
    session = args.session or default_session()
    check_name("session", session)
    return UiConfig(
        capture=CaptureConfig(robot=robot, session=session, task=task, source="web",
                              demonstrations=args.demos),
        dialogue=DialogueConfig(robot=robot, task=task, answerer="web",
                                speech=speech_from_args(args), session=session),
        texts=PageTexts(title=args.title, opening=args.opening or ASKING_OPENING,
                        explain=args.explain),
        bind=args.ui_bind,
        port=args.ui_port,
        token=page_token(args.ui_bind),
    )


def build_teaching(config: UiConfig, bus: Bus, voice, answerer: WebAnswerer) -> Teaching:
    """The capture and the dialogue of the session, fed by the page."""
    from taskpref.services.capture import CaptureService
    from taskpref.services.dialogue import DialogueService

    from .sources import WebActions
    from .teaching import Teaching

    actions = WebActions(config.capture.task)
    return Teaching(
        config.capture.task, bus, CaptureService(config.capture, bus, actions), actions,
        DialogueService(config.dialogue, bus, answerer, voice), answerer, config.texts,
    )


def undo_reply(session: str, undo, parameters: str) -> bytes | None:
    """rpc/undo?session=S (`taskpref undo`): the experimenter takes the last action of S
    back; only S's capture replies."""
    asked = dict(p.partition("=")[::2] for p in re.split(r"[;&]", parameters) if p)
    if asked.get("session") != session:
        return None
    return json.dumps(undo("experimenter")).encode()


def another_dialogue(bus: Bus, key: str, stop: threading.Event, *,
                     gone_within_s: float = 15.0) -> str | None:
    """Why this process must not be the robot's dialogue (another one holds its token), or
    None. Two dialogues would both ask every question and answer it twice. A token left by
    a process that was just killed (this one, restarted) goes within the router's lease, so
    a token is waited for to go for `gone_within_s` before it counts."""
    try:
        bus.wait_for_liveliness(key, 1.0)
    except TimeoutError:
        return None
    token = _Token()
    bus.watch_liveliness(key, token.changed)  # with history: the token there now, then its end
    if not token.wait(lambda: token.present is not None, 1.0):
        return None  # gone between the two looks
    deadline = time.monotonic() + gone_within_s
    while not stop.is_set() and time.monotonic() < deadline:
        if token.wait(lambda: token.present is False, 0.5):
            return None
    if stop.is_set():
        return None
    return (f"another dialogue runs for this robot ({key}): it would ask the page's questions"
            " too; stop it (`taskpref up --ui` starts none)")


def say_farewell(server: PageServer, state: dict) -> None:
    """The open pages shown the last state (the session done, or paused) before the page's
    server goes; logged when one of them did not say it shows it."""
    shown, pages = server.farewell(state, FAREWELL_S)
    if shown < pages:
        log.warning("%s: %d of %d open pages did not show the end within %g s",
                    SERVICE, pages - shown, pages, FAREWELL_S)
    else:
        log.info("%s: the %s state shown on %d open pages", SERVICE, state["phase"], pages)


class _Token:
    """Whether a liveliness token is there (None: not heard of yet), fed by the bus."""

    def __init__(self):
        self.present: bool | None = None
        self._changed = threading.Condition()

    def changed(self, key: str, alive: bool) -> None:
        with self._changed:
            self.present = alive
            self._changed.notify_all()

    def wait(self, predicate, timeout_s: float) -> bool:
        with self._changed:
            return self._changed.wait_for(predicate, timeout_s)


def run(args: argparse.Namespace) -> int:
    from taskpref.services.kit.process import serve_process
    from taskpref.services.runtime import open_bus, zenoh_options

    options = zenoh_options(args)
    config = config_from_args(args, options.robot)
    return serve_process(
        SERVICE, options.robot, open_bus(options),
        lambda bus, stop, resources: plan(config, bus, stop, resources,
                                          peer_timeout_s=args.peer_timeout),
        about=f"{config.capture.describe()}; {config.dialogue.describe()}",
    )


def plan(config: UiConfig, bus: Bus, stop: threading.Event, resources: ExitStack, *,
         peer_timeout_s: float = 0.0) -> Plan:
    """The page's process: its voice, the page's server and the session's teaching (the
    capture and the dialogue, fed by the page). It is the robot's dialogue unless another
    one is (then it does not start); it waits for the learner, whose tokens (coming again
    after a restart, or going) reach it as messages; at the end the open pages are shown
    the last state and the line being said is finished."""
    from taskpref.services.dialogue import make_voice
    from taskpref.services.kit.process import Plan, Watch

    from .server import PageServer
    from .sources import WebAnswerer

    c = config.capture
    voice = resources.enter_context(make_voice(config.dialogue.speech))
    answerer = resources.enter_context(WebAnswerer())
    teaching = build_teaching(config, bus, voice, answerer)
    server = resources.enter_context(
        PageServer(config.bind, config.port, teaching.commands.put, teaching.page,
                   access=config.access))
    teaching.show = server.show
    log.info("%s: session %s: the page is at %s (give --session %s to continue it after a"
             " restart)", SERVICE, c.session, page_url(config.bind, server.port, config.token),
             c.session)

    def finish(stop: threading.Event) -> None:
        say_farewell(server, teaching.last_state())
        teaching.dialogue.finish()

    return Plan(
        teaching, teaching.subscriptions(),
        prepare=lambda: another_dialogue(bus, alive_key(c.robot, DIALOGUE), stop),
        queryables={rpc_key(c.robot, "status"): teaching.dialogue.status,
                    rpc_key(c.robot, "undo"): lambda key, parameters, payload: undo_reply(
                        c.session, teaching.undo_from, parameters)},
        peer_timeout_s=peer_timeout_s, watches=[Watch(f"{teaching.learner_alive_key}/**")],
        start=teaching.start, finish=finish,
    )
