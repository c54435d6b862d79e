"""Replay a recording on Zenoh, learn it again offline, or turn it into a dashboard file.

    taskpref replay out/recordings/nemo-20261212-101500.mcap          # original timing
    taskpref replay rec.mcap --speed 4 --loop                         # 4x, again and again
    taskpref replay rec.mcap --speed 0 --robot lab2 --session again   # at once, renamed
    taskpref replay rec.mcap --channels demo,action --session s2 --wait-for learner,dialogue
    taskpref replay rec.mcap --relearn       # the learner again, offline: same models?
    taskpref replay rec.mcap --rrd rec.rrd   # the dashboard's Rerun recording, offline

Republishing keeps each message's bytes, and the gaps between the recorder's receive times
(divided by --speed; 0 = as fast as possible). Renaming rewrites the key and the message's
`session` field, so a live learner takes a renamed session as a new one; with --loop every
pass after the first gets the session suffix ".<pass>" for the same reason. --channels
picks channels: a live learner and dialogue want only demo and action (the learner asks its
own questions and the dialogue answers them); a dashboard wants everything.

--relearn runs the recorded learner configuration over the recorded inputs, offline, and
exits 0 only if every model update is the recorded one: the same bits, or on another machine
the same within a tolerance, saying what differs (see taskpref.tools.recordings.relearn).
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import msgspec
from taskpref.schemas import keys
from taskpref.schemas.messages import encode
from taskpref.schemas.shipped import user_file
from taskpref.schemas.topology import REPLAY
from taskpref.tools.recordings.recording import (
    RecordedMessage,
    Recording,
    RecordingError,
    open_recording,
)
from taskpref.tools.report.output import write_json
from taskpref.tools.report.progress import TerminalBar

__all__ = ["add_arguments", "run", "Renaming", "replay"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from taskpref.services.runtime import add_zenoh_arguments

    parser.add_argument("file", type=Path, metavar="FILE.mcap", help="a taskpref recording")
    g = parser.add_argument_group("replay")
    g.add_argument("--speed", type=float, default=1.0,
                   help="time factor: 2 is twice as fast, 0 as fast as possible (default 1)")
    g.add_argument("--loop", action="store_true", help="start again at the end, until Ctrl-C")
    g.add_argument("--channels", default=None, metavar="C1,C2",
                   help=f"only these channels (of {', '.join(keys.CHANNELS)}; default all but gap)")
    g.add_argument("--session", action="append", default=[], metavar="[OLD=]NEW",
                   help="rename a session (NEW alone: the recording's only session);"
                   " repeatable")
    g.add_argument("--topic", action="append", default=[], metavar="OLD=NEW",
                   help="publish key OLD (a recorded topic) on key NEW instead; repeatable")
    g.add_argument("--wait-for", default=None, metavar="SERVICE[,SERVICE]",
                   help="wait for these services' liveliness tokens before publishing")
    g.add_argument("--linger", type=float, default=1.0, metavar="SECONDS",
                   help="stay connected this long after the last message: closing a Zenoh"
                   " session drops what it has not sent yet, and subscribers that missed"
                   " some can still fetch them from this publisher's cache (default 1; with"
                   " 0 a full-speed replay lost its last messages)")
    g.add_argument("--quiet", action="store_true", help="no progress output")
    g = parser.add_argument_group("offline (no Zenoh)")
    g.add_argument("--relearn", action="store_true",
                   help="learn the recorded sessions again and compare the model updates")
    g.add_argument("--report", type=Path, default=None, metavar="FILE.json",
                   help="with --relearn: write the comparison as JSON")
    g.add_argument("--rrd", type=Path, default=None, metavar="OUT.rrd",
                   help="write the dashboard's Rerun recording of the file")
    g.add_argument("--user", type=user_file, default=None,
                   help="with --rrd: the virtual user file (or shipped name), for the KL"
                        " divergence to it")
    g.add_argument("--seed", type=int, default=None,
                   help="with --user: the virtual user's seed (default: the recorded"
                   " learner's, as `taskpref demo` uses one seed for both)")
    # The robot option of the Zenoh group renames the robot (default: the recorded one).
    add_zenoh_arguments(parser, role=REPLAY)
    parser.set_defaults(robot=None)


def run(args: argparse.Namespace) -> int:
    if args.speed < 0:
        raise ValueError(f"--speed {args.speed:g}: must be >= 0 (0 = as fast as possible)")
    if args.linger < 0:
        raise ValueError(f"--linger {args.linger:g}: must be >= 0")
    channels = _channels(args.channels)
    with open_recording(args.file) as recording:
        if args.relearn:
            return _relearn(recording, args.report, args.quiet)
        if args.rrd is not None:
            return _rrd(recording, args.rrd, args.user, args.seed)
        renaming = Renaming.parse(recording, args.robot, args.session, args.topic)
        return _replay_on_zenoh(recording, args, channels, renaming)


# -- renaming ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Renaming:
    """How recorded keys and sessions become published ones."""

    robot: str | None = None  # every robot becomes this one
    sessions: dict[str, str] | None = None  # old session -> new
    topics: dict[str, str] | None = None  # recorded key -> published key (wins over the rest)

    @classmethod
    def parse(cls, recording: Recording, robot: str | None, sessions: list[str],
              topics: list[str]) -> Renaming:
        """From the command line; ValueError names the option that is wrong."""
        if robot is not None:
            keys.check_name("robot", robot)
        renamed: dict[str, str] = {}
        for item in sessions:
            old, sep, new = item.rpartition("=")
            if not sep:
                if len(recording.sessions) != 1:
                    raise ValueError(f"--session {new}: the recording has"
                                     f" {len(recording.sessions)} sessions"
                                     f" ({', '.join(sorted(recording.sessions))}); say"
                                     " which: --session OLD=NEW")
                (old,) = recording.sessions
            if old not in recording.sessions:
                raise ValueError(f"--session {item}: no session {old!r} in the recording"
                                 f" (it has {', '.join(sorted(recording.sessions))})")
            renamed[old] = keys.check_name("session", new)
        mapped: dict[str, str] = {}
        known = set(recording.topics.values())
        for item in topics:
            old, sep, new = item.partition("=")
            if not sep or not old or not new:
                raise ValueError(f"--topic {item!r}: expected OLD=NEW")
            if old not in known:
                raise ValueError(f"--topic {item}: no topic {old!r} in the recording")
            if any(c in new for c in "*$?#") or new.startswith("/") or new.endswith("/"):
                raise ValueError(f"--topic {item}: {new!r} is not a concrete key expression")
            mapped[old] = new
        return cls(robot, renamed or None, mapped or None)

    def apply(self, m: RecordedMessage, suffix: str = "") -> tuple[str, bytes]:
        """The key and payload to publish for a recorded message."""
        session = (self.sessions or {}).get(m.session, m.session) + suffix
        payload = m.payload
        if session != m.session:
            try:
                decoded = keys.decoder_for(m.channel).decode(m.payload)
            except (msgspec.DecodeError, msgspec.ValidationError) as exc:
                raise RecordingError(f"{m.key} seq {m.sequence}: cannot rename the session of"
                                     f" a message that does not decode: {exc}") from None
            payload = encode(msgspec.structs.replace(decoded, session=session))
        if self.topics and m.key in self.topics:
            return self.topics[m.key], payload
        return keys.channel_key(self.robot or m.robot, session, m.channel), payload


# -- on Zenoh ------------------------------------------------------------------------------


def replay(messages: Callable[[], Iterator[RecordedMessage]], publish: Callable[[str, bytes], None],
           renaming: Renaming, *, speed: float, stop: threading.Event, loop: bool = False,
           on_message: Callable[[int], None] = lambda n: None,
           sleep: Callable[[float], object] | None = None,
           monotonic: Callable[[], float] = time.monotonic) -> int:
    """Publish the recording (pass after pass when `loop`) until done or `stop`.

    messages() gives a fresh iterator per pass; returns how many messages were published.
    The pace follows the log times: message i goes out (t_i - t_0) / speed after the pass
    began (speed 0: no waiting).
    """
    wait = sleep or (lambda s: stop.wait(s))
    published, passes = 0, 0
    while not stop.is_set():
        suffix = f".{passes}" if passes else ""
        start, first = monotonic(), None
        for m in messages():
            if stop.is_set():
                break
            if speed > 0:
                first = m.log_time_ns if first is None else first
                delay = start + (m.log_time_ns - first) / 1e9 / speed - monotonic()
                if delay > 0:
                    wait(delay)
                    if stop.is_set():
                        break
            publish(*renaming.apply(m, suffix))
            published += 1
            on_message(published)
        passes += 1
        if not loop:
            break
    return published


def _replay_on_zenoh(recording: Recording, args: argparse.Namespace, channels: set[str],
                     renaming: Renaming) -> int:
    from taskpref.services.runtime import StopSignal, open_bus, wait_for_liveliness, zenoh_options

    if args.robot is None:  # the Zenoh options want a robot name: the recorded one
        args.robot = sorted(recording.robots)[0]
    options = zenoh_options(args)
    total = recording.count(channels) if not args.loop else 0
    say = _say(args.quiet)
    say(f"replay: {recording.path}: {recording.message_count} messages,"
        f" {len(recording.sessions)} session(s), {recording.duration_s:.1f} s recorded;"
        f" speed {'max' if args.speed == 0 else f'{args.speed:g}x'}"
        f"{', looping' if args.loop else ''}; {options.describe()}")
    with StopSignal() as stop, open_bus(options) as bus, \
            TerminalBar("replay", total or 1, args.quiet, remaining=not args.loop) as bar:
        if args.wait_for:
            services = [s.strip() for s in args.wait_for.split(",") if s.strip()]
            wait_for_liveliness(bus, [keys.alive_key(renaming.robot or args.robot, s)
                                      for s in services], max(options.connect_timeout_s, 10.0))
        started = time.monotonic()
        progress = _progress(bar, say, total)
        n = replay(lambda: recording.messages(channels), bus.publish, renaming,
                   speed=args.speed, stop=stop.event, loop=args.loop, on_message=progress)
        elapsed = time.monotonic() - started
        stop.event.wait(args.linger)
    interrupted = stop.received is not None
    say(f"replay: published {n} messages in {elapsed:.2f} s"
        f" ({n / elapsed if elapsed > 0 else 0:.0f}/s){'; interrupted' if interrupted else ''}")
    return 0


def _progress(bar: TerminalBar, say: Callable[[str], None], total: int) -> Callable[[int], None]:
    """A bar on a terminal; otherwise a line every 10% (or every 1000 messages when looping)."""
    step = max(1, total // 10) if total else 1000
    last = [time.monotonic()]

    def on_message(n: int) -> None:
        if bar.bar is not None:
            bar.bar.update(bar.task, completed=n if not total else min(n, total))
        elif n % step == 0 and time.monotonic() - last[0] > 0.5:
            last[0] = time.monotonic()
            say(f"replay: {n}" + (f"/{total}" if total else "") + " messages")

    return on_message


# -- offline -------------------------------------------------------------------------------


def _relearn(recording: Recording, report: Path | None, quiet: bool) -> int:
    from taskpref.tools.recordings.relearn import TOLERANCE, group_sessions, relearn_session

    say = _say(quiet)
    sessions = group_sessions(recording.messages())
    versions = {k.removeprefix("version."): v
                for k, v in recording.metadata.get("taskpref", {}).items()
                if k.startswith("version.")}
    comparisons = []
    with TerminalBar("relearn", len(sessions), quiet) as bar:
        for i, (name, messages) in enumerate(sorted(sessions.items()), 1):
            c = relearn_session(name, messages, versions)
            comparisons.append(c)
            if bar.bar is not None:
                bar.bar.update(bar.task, completed=i)
            print(f"session {name}: {c.relearned} model updates relearned from {c.inputs}"
                  f" inputs ({c.rejected} refused), {c.recorded} recorded: {c.verdict}")
    same = all(c.same for c in comparisons)
    say(f"relearn: {sum(c.same for c in comparisons)} of {len(comparisons)} session(s)"
        f" reproduce the recorded model updates ({sum(c.identical for c in comparisons)}"
        f" identical, the others within the tolerance {TOLERANCE:g})")
    if report is not None:
        write_json(report, {"file": str(recording.path), "same": same,
                            "identical": all(c.identical for c in comparisons),
                            "tolerance": TOLERANCE,
                            "sessions": [c.report() for c in comparisons]})
    return 0 if same else 1


def _rrd(recording: Recording, out: Path, user: Path | None, seed: int | None) -> int:
    from taskpref.services.dashboard.offline import write_rrd

    if seed is None:
        seed = _recorded_seed(recording)
    records = ((m.key, m.payload, m.log_time_ns) for m in recording.messages())
    n = write_rrd(records, out, user=user, seed=seed)
    print(f"replay: {n} messages of {recording.path} logged to {out}")
    return 0


# Gap records are the recorder's notes in its own file, never published.
REPLAYED_BY_DEFAULT = frozenset(keys.CHANNELS) - {"gap"}


def _recorded_seed(recording: Recording) -> int:
    """The seed in the first SessionConfigured of the recording (0 if there is none)."""
    for m in recording.messages({"config"}):
        config = keys.decoder_for("config").decode(m.payload).config
        if isinstance(config.get("seed"), int):
            return config["seed"]
    return 0


def _channels(value: str | None) -> set[str]:
    if value is None:
        return set(REPLAYED_BY_DEFAULT)
    chosen = {c.strip() for c in value.split(",") if c.strip()}
    unknown = chosen - set(keys.CHANNELS)
    if unknown or not chosen:
        raise ValueError(f"--channels {value!r}: unknown {', '.join(sorted(unknown)) or 'empty'}"
                         f"; known: {', '.join(keys.CHANNELS)}")
    return chosen


def _say(quiet: bool) -> Callable[[str], None]:
    return (lambda line: None) if quiet else (lambda line: print(line, file=sys.stderr))

