"""The robot's lines said in order, one at a time, without holding up the dialogue.

    with make_voice(config) as voice:              # a speaker (speech.py) and what it needs
        voice.say(Line("s1", "Okay!", "feedback", "q1", "s1-0003-feedback"))
        for line, spoken in voice.said():          # the lines said since the last look
            ...                                    # published as Utterances by the caller
        for line, spoken in voice.stop():          # the end: the line playing is finished,
            ...                                    # the lines waiting come back unspoken

With espeak a line takes as long as it is spoken, so a thread of the voice's own says the
lines (`SpeechThread`) and the dialogue's worker goes on taking answers and questions
meanwhile; it publishes each line once `said()` hands it back, `spoken` as the player's exit
code says. At most `backlog` lines wait: a line that finds the queue full is not said, and
comes back from `said()` at once, unspoken, logged (once, then counted in `unsaid`).
Text and silence take no time: they are said on the caller's thread (`AtOnce`).
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from typing import Protocol, TextIO

from .speech import Closing, EspeakSpeaker, Speaker, SpeechConfig, make_speaker

__all__ = ["BACKLOG", "Line", "Voice", "AtOnce", "SpeechThread", "make_voice"]

log = logging.getLogger(__name__)

BACKLOG = 16  # lines waiting behind the one being said (a question lasts 2 to 4 s)


@dataclass(frozen=True)
class Line:
    """One line to say, and what its Utterance will carry."""

    session: str
    text: str
    role: str
    question_id: str | None
    name: str  # its WAV file's stem, unique per line


Said = tuple[Line, bool]  # the line, and whether a sound was made


class Voice(Protocol):
    unsaid: int  # lines never said: the backlog was full

    def say(self, line: Line) -> None: ...

    def said(self) -> list[Said]:
        """The lines said (or refused) since the last call, in the order they were said."""
        ...

    def stop(self) -> list[Said]:
        """Say no more: the lines said since the last `said()`, then those never said."""
        ...

    def close(self) -> None: ...


class AtOnce(Closing):
    """A speaker that keeps nobody waiting (text, none), on the caller's thread."""

    def __init__(self, speaker: Speaker):
        self.speaker = speaker
        self.unsaid = 0
        self._said: list[Said] = []

    def say(self, line: Line) -> None:
        self._said.append((line, self.speaker.say(line.text, line.name)))

    def said(self) -> list[Said]:
        done, self._said = self._said, []
        return done

    def stop(self) -> list[Said]:
        return self.said()

    def close(self) -> None:
        self.speaker.close()


_END = None  # queued by stop(): the thread ends once it reaches it


class SpeechThread(Closing):
    """The lines said by `speaker` on a thread of their own, one at a time, in order.

    say() never waits (the caller is the dialogue's worker); close() stops the thread: the
    line being said is finished (within the speaker's timeouts), no other is begun.
    """

    def __init__(self, speaker: Speaker, backlog: int = BACKLOG):
        if backlog < 1:
            raise ValueError(f"backlog must be >= 1, got {backlog}")
        self.speaker = speaker
        self.backlog = backlog
        self.unsaid = 0  # lines refused: the backlog was full
        self.left = 0  # lines still waiting when stop() came: never begun (the thread's)
        self._waiting: queue.Queue[Line | None] = queue.Queue(maxsize=backlog)
        self._said: queue.SimpleQueue[Said] = queue.SimpleQueue()
        self._stopping = threading.Event()
        self._saying: Line | None = None  # the line being said (the thread's)
        self._thread = threading.Thread(target=self._speak, name="speech", daemon=True)
        self._thread.start()

    def say(self, line: Line) -> None:
        if self._stopping.is_set():
            self._refuse(line, "the voice has stopped")
            return
        try:
            self._waiting.put_nowait(line)
        except queue.Full:
            self._refuse(line, f"{self.backlog} lines are waiting to be said")

    def said(self) -> list[Said]:
        done = []
        while True:
            try:
                done.append(self._said.get_nowait())
            except queue.Empty:
                return done

    def stop(self) -> list[Said]:
        if not self._stopping.is_set():
            self._stopping.set()
            saying = self._saying
            if saying is not None:
                log.info("speech: stopping once the line being said is finished (%r)",
                         saying.text[:60])
            self._waiting.put(_END)  # room is made: from now on the thread begins no line
            self._thread.join()
        return self.said()

    def close(self) -> None:
        self.stop()
        self.speaker.close()
        if self.unsaid or self.left:
            log.info("speech: lines never said, published unspoken: %d (the backlog full: %d,"
                     " waiting when the voice stopped: %d)", self.unsaid + self.left,
                     self.unsaid, self.left)

    def _speak(self) -> None:
        while (line := self._waiting.get()) is not _END:
            if self._stopping.is_set():
                self.left += 1
                self._said.put((line, False))
                continue
            self._saying = line
            try:
                spoken = self.speaker.say(line.text, line.name)
            except Exception:  # a bug in a speaker must not silence the rest
                log.exception("speech: saying %r failed", line.name)
                spoken = False
            self._saying = None
            self._said.put((line, spoken))

    def _refuse(self, line: Line, why: str) -> None:
        self.unsaid += 1
        if self.unsaid == 1:  # once, not once per line of a flood
            log.warning("speech: %s: %r is published unspoken; later lines refused are"
                        " counted", why, line.text[:60])
        self._said.put((line, False))


def make_voice(config: SpeechConfig, *, out: TextIO | None = None) -> AtOnce | SpeechThread:
    """The voice of `config`, checked first (`speech.check_speech`)."""
    speaker = make_speaker(config, out=out)
    if isinstance(speaker, EspeakSpeaker):
        return SpeechThread(speaker)
    return AtOnce(speaker)
