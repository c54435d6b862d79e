"""The robot's voice: espeak-ng when it is installed, text on a stream otherwise, or nothing.

    with make_speaker(enabled=True, voice="en") as speaker:
        spoken = speaker.say("After taking the bread, do you always spread butter?")

`say` never blocks the caller for long: `EspeakSpeaker` hands the text to one speech thread
through a bounded queue, and that thread runs `espeak-ng` with a timeout per line. With
speech off (`SilentSpeaker`) nothing is spawned and nothing is printed; the utterances are
still published on .../speech by the dialogue service.
"""

from __future__ import annotations

import logging
import queue
import shutil
import subprocess
import sys
import threading
from typing import Protocol, TextIO

__all__ = [
    "ESPEAK",
    "Speaker",
    "SilentSpeaker",
    "TextSpeaker",
    "EspeakSpeaker",
    "make_speaker",
]

log = logging.getLogger(__name__)

ESPEAK = "espeak-ng"


class Speaker(Protocol):
    def say(self, text: str) -> bool:
        """Start saying `text`; True if it goes to a voice (not only to text)."""
        ...

    def close(self) -> None: ...


class Closing:
    """A context manager that calls close() on exit (speakers and answerers own threads)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pass


class SilentSpeaker(Closing):
    """Speech off: says nothing, spawns nothing."""

    def say(self, text: str) -> bool:
        return False


class TextSpeaker(Closing):
    """No TTS engine: the line is written to a stream (stdout by default)."""

    def __init__(self, out: TextIO | None = None):
        self.out = out if out is not None else sys.stdout

    def say(self, text: str) -> bool:
        print(f"robot: {text}", file=self.out, flush=True)
        return False


class EspeakSpeaker(Closing):
    """espeak-ng in a subprocess, one line at a time, on a speech thread of its own.

    executable: path of espeak-ng.
    voice:      espeak-ng voice name ("en", "en-us", ...).
    timeout_s:  longest one line may take before its process is killed.
    max_queued: lines waiting beyond this are dropped (and logged): speech never backs up.
    """

    def __init__(
        self, executable: str, voice: str = "en", *, timeout_s: float = 20.0, max_queued: int = 8
    ):
        self.executable = executable
        self.voice = voice
        self.timeout_s = timeout_s
        self.failures = 0
        self._queue: queue.Queue[str | None] = queue.Queue(maxsize=max_queued)
        self._thread = threading.Thread(target=self._run, name="espeak", daemon=True)
        self._thread.start()

    def command(self, text: str) -> list[str]:
        return [self.executable, "-v", self.voice, "--", text]

    def say(self, text: str) -> bool:
        try:
            self._queue.put_nowait(text)
        except queue.Full:
            log.warning("speech is behind; not saying %r", text)
            return False
        return True

    def close(self) -> None:
        """Let the line being said finish (up to its timeout), drop the rest, stop the thread."""
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._queue.put(None)
        self._thread.join(self.timeout_s + 1.0)
        if self.failures > 1:
            log.warning("%d lines could not be spoken", self.failures)

    def _run(self) -> None:
        while (text := self._queue.get()) is not None:
            try:
                done = subprocess.run(
                    self.command(text), timeout=self.timeout_s, check=False,
                    stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                )
                reason = None if done.returncode == 0 else (
                    f"exit code {done.returncode}: {done.stderr.strip()[:200]}"
                )
            except (OSError, subprocess.TimeoutExpired) as exc:
                reason = str(exc)
            if reason is not None:
                self.failures += 1
                if self.failures == 1:  # once, not once per line
                    log.warning("%s failed (%s); later failures are counted", ESPEAK, reason)


def make_speaker(
    enabled: bool = True, voice: str = "en", *, out: TextIO | None = None
) -> SilentSpeaker | TextSpeaker | EspeakSpeaker:
    """Speech off -> silent; espeak-ng on PATH -> its voice; otherwise the text on `out`."""
    if not enabled:
        return SilentSpeaker()
    executable = shutil.which(ESPEAK)
    if executable is None:
        log.info("%s not found: the robot's lines are printed, not spoken", ESPEAK)
        return TextSpeaker(out)
    return EspeakSpeaker(executable, voice)
