"""Recorder throughput: a recording replayed at full speed into a recorder, nothing lost?

    taskpref bench-record                      # 3 runs of 20000 messages, out/bench/
    taskpref bench-record --recording rec.mcap --messages 50000 --runs 5

Set-up: a router and a recorder (`taskpref record`, flushing every second) run as child
processes on a free loopback port (their output in a temporary children.log; tools/bench/
client.py). This process
replays the source recording (default: a fresh `taskpref demo` recording with strategy A) with
`taskpref replay`'s code at speed 0, pass after pass (each pass under new session names,
as `replay --loop` does) until --messages are published, from one Zenoh client session
(AdvancedPublishers, as every service publishes). Once the publisher is done, the partial
file is read back every 0.25 s (`recover.survey`: the file is still being written) until
the recorder holds every message; then it is stopped with SIGINT and its finished file is
compared message by message with what was published.

Reported per run: publish rate (messages/s over the publishing span), recorder rate
(messages/s between the first and last receive time in the file), MB/s of payload, and
lost = published messages missing from the file (0 is the requirement); the median over
runs (tools/report/stats.py), in bench-record.json (flat keys `recorder_msgs_per_s.median`,
...) and a table.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass
from datetime import UTC, datetime
from pathlib import Path

from taskpref.schemas import keys
from taskpref.tools.bench.client import BenchError, Harness
from taskpref.tools.report.output import write_json
from taskpref.tools.report.progress import TerminalBar
from taskpref.tools.report.stats import load_average, machine, show, summary, table
from taskpref.tools.run.supervisor import free_endpoint

__all__ = ["add_arguments", "run", "RunResult"]

ROBOT = "benchrec"
STARTUP_S = 30.0


@dataclass
class RunResult:
    published: int
    recorded: int
    lost: int
    publish_s: float
    publish_msgs_per_s: float
    recorder_msgs_per_s: float
    payload_mb_per_s: float
    drain_s: float  # from the last publish until the recorder held everything


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--recording", type=Path, default=None, metavar="FILE.mcap",
                        help="the source recording (default: a new `taskpref demo` recording)")
    parser.add_argument("--messages", type=int, default=20_000,
                        help="messages published per run (default 20000)")
    parser.add_argument("--runs", type=int, default=3, help="runs (default 3)")
    parser.add_argument("--out", type=Path, default=Path("out/bench"),
                        help="directory of bench-record.json (default out/bench)")
    parser.add_argument("--quiet", action="store_true",
                        help="no progress and no table; only what was lost and the path written")


def run(args: argparse.Namespace) -> int:
    from taskpref.tools.recordings.recording import open_recording

    if args.messages < 1 or args.runs < 1:
        raise ValueError("--messages and --runs must be at least 1")
    say = (lambda line: None) if args.quiet else (lambda line: print(line, file=sys.stderr))
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="bench-record-") as tmp:
        work = Path(tmp)
        source = args.recording or _demo_recording(work, say)
        with open_recording(source) as rec:
            messages = [m for m in rec.messages() if m.channel != "gap"]
        say(f"bench-record: {len(messages)} messages per pass from {source}")
        results = []
        for i in range(args.runs):
            try:
                r = _one_run(messages, args.messages, work / f"run{i}", args.quiet)
            except BenchError as exc:
                print(f"taskpref bench-record: {exc}", file=sys.stderr)
                return 1
            results.append(r)
            say(f"bench-record: run {i + 1}/{args.runs}: {r.published} published at"
                f" {r.publish_msgs_per_s:.0f}/s, recorder {r.recorder_msgs_per_s:.0f}/s,"
                f" lost {r.lost}")
    record = _record(results, source if args.recording else None, len(messages))
    json_path = write_json(args.out / "bench-record.json", record)
    if not args.quiet:
        show(_table(record))
    print(f"lost {record['lost.total']} of {sum(r.published for r in results)} messages")
    print(f"wrote {json_path}")
    return 0 if all(r.lost == 0 for r in results) else 1


def _demo_recording(work: Path, say) -> Path:
    out = work / "source.mcap"
    say("bench-record: recording a `taskpref demo` (strategy A) as the source")
    done = subprocess.run(
        [sys.executable, "-m", "taskpref.tools.cli", "demo", "--endpoint",
         free_endpoint(), "--robot", ROBOT, "--strategy", "A", "--demos", "5",
         "--record", str(out), "--snapshot-dir", str(work / "snapshots"),
         "--dashboard", "none"],
        stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=300)
    if done.returncode != 0:
        raise RuntimeError(f"taskpref demo failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return out


def _one_run(messages, n: int, work: Path, quiet: bool) -> RunResult:
    from taskpref.services.runtime import ZenohOptions, open_bus
    from taskpref.tools.recordings.replay import Renaming, replay

    work.mkdir(parents=True)
    endpoint = free_endpoint()
    file = work / "recorded.mcap"
    published: list[tuple[str, bytes]] = []
    stop = threading.Event()
    with Harness(work / "children.log") as harness:
        router = harness.start("router", ["router", "--listen", endpoint, "--robot", ROBOT])
        options = ZenohOptions(connect=(endpoint,), robot=ROBOT, connect_timeout_s=STARTUP_S)
        with open_bus(options) as bus:
            harness.wait_alive(bus, [keys.alive_key(ROBOT, "router")], [router], STARTUP_S)
            recorder = harness.start("recorder", ["record", "--connect", endpoint, "--robot",
                                                  ROBOT, "--out", str(file)])
            harness.wait_alive(bus, [keys.alive_key(ROBOT, "recorder")], [recorder], STARTUP_S)

            def publish(key: str, payload: bytes) -> None:
                bus.publish(key, payload)
                published.append((key, payload))
                if len(published) >= n:
                    stop.set()

            renaming = Renaming(robot=ROBOT)
            with TerminalBar("publishing", n, quiet) as bar:
                def progress(count: int) -> None:
                    if bar.bar is not None and count % 100 == 0:
                        bar.bar.update(bar.task, completed=count)

                started = time.perf_counter()
                replay(lambda: iter(messages), publish, renaming, speed=0.0, stop=stop,
                       loop=True, on_message=progress)
                publish_s = time.perf_counter() - started
            drain_started = time.perf_counter()
            _wait_until_recorded(file, len(published))
            drain_s = time.perf_counter() - drain_started
        if harness.stop(recorder) != 0:  # SIGTERM: the recorder finishes its file
            raise BenchError(f"the recorder failed{harness.tail()}")
    return _compare(file, published, publish_s, drain_s)


def _wait_until_recorded(file: Path, n: int, patience_s: float = 10.0) -> None:
    """Until the file being written holds n messages, or no progress for patience_s."""
    from taskpref.tools.recordings.salvage import survey

    last, last_change = -1, time.monotonic()
    while time.monotonic() - last_change < patience_s:
        try:
            count = sum(survey(file).messages.values())
        except (OSError, ValueError):
            count = 0  # not written yet
        if count >= n:
            return
        if count != last:
            last, last_change = count, time.monotonic()
        time.sleep(0.25)


def _compare(file: Path, published: list[tuple[str, bytes]], publish_s: float,
             drain_s: float) -> RunResult:
    from taskpref.tools.recordings.recording import open_recording

    with open_recording(file) as rec:
        got = [(m.key, m.payload, m.log_time_ns) for m in rec.messages()]
    recorded = {(k, p) for k, p, _ in got}
    lost = sum((k, p) not in recorded for k, p in published)
    span_s = (max(t for *_, t in got) - min(t for *_, t in got)) / 1e9 if len(got) > 1 else 0
    payload = sum(len(p) for _, p, _ in got)
    return RunResult(
        published=len(published), recorded=len(got), lost=lost, publish_s=publish_s,
        publish_msgs_per_s=len(published) / publish_s if publish_s else 0.0,
        recorder_msgs_per_s=len(got) / span_s if span_s else 0.0,
        payload_mb_per_s=payload / span_s / 1e6 if span_s else 0.0, drain_s=drain_s)


def _record(results: list[RunResult], source: Path | None, per_pass: int) -> dict:
    record: dict = {}
    for name in ("publish_msgs_per_s", "recorder_msgs_per_s", "payload_mb_per_s", "drain_s"):
        values = [getattr(r, name) for r in results]
        record[f"{name}.median"] = summary(values)["median"]
        record[f"{name}.runs"] = values
    record["lost.total"] = sum(r.lost for r in results)
    record["runs"] = [asdict(r) for r in results]
    record["meta"] = {"date": datetime.now(UTC).isoformat(timespec="seconds"), **machine(),
                      "load_average": load_average(),
                      "source": str(source) if source else "taskpref demo --strategy A",
                      "messages_per_pass": per_pass}
    return record


def _table(record: dict):
    runs = record["runs"]
    t = table(f"Recorder throughput: {len(runs)} run(s) of {runs[0]['published']} messages"
              " (a replay at full speed, one publisher process, loopback)",
              ("", "median", "unit"), text=("unit",))
    t.add_row("publish", f"{record['publish_msgs_per_s.median']:.0f}", "messages/s")
    t.add_row("recorder", f"{record['recorder_msgs_per_s.median']:.0f}",
              f"messages/s ({record['payload_mb_per_s.median']:.2f} MB/s of payload)")
    t.add_row("drain", f"{record['drain_s.median']:.2f}", "s after the last publish")
    return t
