"""The robot's voice: espeak-ng, the lines as text, or nothing (the robot's own voice).

    config = SpeechConfig("espeak", voice="en-us", rate=160, pitch=40, out_dir=Path("wav"))
    with make_speaker(config) as speaker:          # checks voice, rate and pitch first
        spoken = speaker.say("After taking the bread, do you always spread butter?", "s1-0001")

`--speech espeak`: each line is synthesized by espeak-ng into a WAV file (kept in `out_dir`
as <name>.wav when given) and then played by the first audio player found (pw-play, paplay,
aplay, sox's play). `say` returns True only when the player played it: espeak-ng itself
exits 0 when it has no audio device, so its exit code says nothing about a sound being made.
A line said while no device takes the audio is published with spoken=False.
`say` blocks for as long as the line plays; the dialogue has it said on a thread of its own
(voice.py), so that it takes answers and questions meanwhile.

`--speech text` prints each line; `--speech none` says nothing: the utterances are still
published on taskpref/<robot>/<session>/speech (Utterance, spoken=False), for a robot that
speaks them with its own voice.
"""

from __future__ import annotations

import argparse
import logging
import os
import shlex
import shutil
import subprocess
import sys
import tempfile
import wave
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, TextIO

__all__ = [
    "ESPEAK",
    "ENGINES",
    "PLAYERS",
    "RATES",
    "PITCHES",
    "SpeechConfig",
    "Speaker",
    "SilentSpeaker",
    "TextSpeaker",
    "EspeakSpeaker",
    "make_speaker",
    "check_speech",
    "add_speech_arguments",
    "speech_from_args",
    "wav_seconds",
]

log = logging.getLogger(__name__)

ESPEAK = "espeak-ng"
ENGINES = ("espeak", "text", "none")
RATES = range(80, 451)  # words per minute espeak-ng speaks at (it clamps others silently)
PITCHES = range(0, 100)
# Players tried in this order: each exits non-zero when no device takes the audio.
PLAYERS = (("pw-play", ()), ("paplay", ()), ("aplay", ("-q",)), ("play", ("-q",)))


@dataclass(frozen=True)
class SpeechConfig:
    """How the robot speaks; validated at construction (the options' names in the errors).

    engine:  "espeak", "text" or "none".
    voice:   espeak-ng voice ("en", "en-us", "en+f3", ...); checked by `check_speech`.
    rate:    words per minute, in RATES.
    pitch:   0..99 (espeak-ng's 50 is its default).
    out_dir: with espeak: every line also written there as <name>.wav.
    player:  the command that plays a WAV file (the file appended), e.g. "aplay -D plughw:1";
             None: the first of PLAYERS installed.
    timeout_s: longest a line may take to synthesize, and again to play.
    """

    engine: str = "espeak"
    voice: str = "en"
    rate: int = 175
    pitch: int = 50
    out_dir: Path | None = None
    player: str | None = None
    timeout_s: float = 30.0

    def __post_init__(self):
        if self.engine not in ENGINES:
            raise ValueError(f"--speech {self.engine}: must be one of {', '.join(ENGINES)}")
        if not self.voice.strip():
            raise ValueError("--voice must not be empty")
        if self.rate not in RATES:
            raise ValueError(f"--rate {self.rate}: must be {RATES.start}..{RATES.stop - 1}"
                             " words per minute")
        if self.pitch not in PITCHES:
            raise ValueError(f"--pitch {self.pitch}: must be {PITCHES.start}..{PITCHES.stop - 1}")
        for option, value in (("--speech-out", self.out_dir), ("--audio-player", self.player)):
            if value is not None and self.engine != "espeak":
                raise ValueError(f"{option} {value}: needs --speech espeak")
        if self.player is not None and not shlex.split(self.player):
            raise ValueError("--audio-player must not be empty")

    def describe(self) -> str:
        if self.engine != "espeak":
            return {"text": "speech as text", "none": "speech off (published only)"}[self.engine]
        wav = f", WAV files in {self.out_dir}" if self.out_dir is not None else ""
        return f"espeak-ng voice {self.voice!r}, rate {self.rate}, pitch {self.pitch}{wav}"


class Speaker(Protocol):
    def say(self, text: str, name: str) -> bool:
        """Say `text` (`name`: its WAV file's stem, unique per line); True only if a sound
        was made."""
        ...

    def close(self) -> None: ...


class Closing:
    """A context manager that calls close() on exit (speakers and answerers own resources)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        pass


class SilentSpeaker(Closing):
    """Speech off: says nothing, spawns nothing."""

    def say(self, text: str, name: str = "") -> bool:
        return False


class TextSpeaker(Closing):
    """The line written to a stream (stdout by default)."""

    def __init__(self, out: TextIO | None = None):
        self.out = out if out is not None else sys.stdout

    def say(self, text: str, name: str = "") -> bool:
        print(f"robot: {text}", file=self.out, flush=True)
        return False


class EspeakSpeaker(Closing):
    """espeak-ng into a WAV file, then an audio player; one line at a time, on the caller's
    thread (a line lasts as long as it is spoken, up to 2 x config.timeout_s).

    executable: espeak-ng's path.
    player:     the audio player's command (without the file), or None: nothing is played.
    """

    def __init__(self, executable: str, config: SpeechConfig, player: list[str] | None):
        self.executable = executable
        self.config = config
        self.player = player
        self.failures = {"synthesis": 0, "playing": 0}
        self._scratch = tempfile.TemporaryDirectory(prefix="taskpref-speech-")

    def say(self, text: str, name: str) -> bool:
        scratch = None
        try:
            # the WAV being made: in out_dir when kept (a link then names it, on one disk)
            fd, made = tempfile.mkstemp(prefix=".taskpref-", suffix=".wav",
                                        dir=self.config.out_dir or self._scratch.name)
            os.close(fd)
            scratch = Path(made)
            if not self._synthesize(text, scratch):
                return False
            played = self.player is not None and self._play(scratch)
            if self.config.out_dir is not None:
                _link_new(scratch, self.config.out_dir, name)
            return played
        except OSError as exc:  # the WAV folder full, gone, ...: the service goes on
            self._failed("synthesis", f"{self.config.out_dir}: {exc}")
            return False
        finally:
            if scratch is not None:
                scratch.unlink(missing_ok=True)

    def close(self) -> None:
        self._scratch.cleanup()
        for what, n in self.failures.items():
            if n > 1:
                log.warning("%s failed for %d lines", what, n)

    def _synthesize(self, text: str, wav: Path) -> bool:
        reason = _failure(_run(espeak_command(self.executable, self.config, text, wav),
                               self.config.timeout_s))
        if reason is None and wav_seconds(wav) <= 0.0:
            reason = "no audio in its output"
        if reason is not None:
            self._failed("synthesis", f"{ESPEAK} {reason}")
        return reason is None

    def _play(self, wav: Path) -> bool:
        reason = _failure(_run([*self.player, str(wav)], self.config.timeout_s))
        if reason is not None:
            self._failed("playing", f"{self.player[0]} {reason}")
        return reason is None

    def _failed(self, what: str, reason: str) -> None:
        self.failures[what] += 1
        if self.failures[what] == 1:  # once, not once per line
            log.warning("%s failed (%s): the line is not spoken; later failures are counted",
                        what, reason)


def espeak_command(executable: str, config: SpeechConfig, text: str, wav: Path) -> list[str]:
    return [executable, "-v", config.voice, "-s", str(config.rate), "-p", str(config.pitch),
            "-w", str(wav), "--", text]


def _run(command: list[str], timeout_s: float) -> subprocess.CompletedProcess | Exception:
    try:
        return subprocess.run(command, timeout=timeout_s, check=False, stdin=subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return exc


def _failure(done: subprocess.CompletedProcess | Exception) -> str | None:
    if isinstance(done, Exception):
        return str(done)
    if done.returncode != 0:
        last = (done.stderr.strip().splitlines() or [""])[-1]
        return f"exit code {done.returncode}: {last[:200]}"
    return None


def _link_new(source: Path, directory: Path, name: str) -> Path:
    """`source` also named directory/<name>.wav, or <name>.2.wav, ... if taken (a link
    refuses to replace a file: no line overwrites another, even of another process)."""
    for n in range(1, 10_000):
        target = directory / (f"{name}.wav" if n == 1 else f"{name}.{n}.wav")
        try:
            os.link(source, target)
        except FileExistsError:
            continue
        return target
    raise FileExistsError(f"{directory}: every name for {name}.wav is taken")


def wav_seconds(path: Path) -> float:
    """The duration of a WAV file; 0.0 if it is not one (or missing)."""
    try:
        with wave.open(str(path), "rb") as w:
            return w.getnframes() / w.getframerate()
    except (OSError, EOFError, wave.Error):
        return 0.0


def find_player(config: SpeechConfig) -> list[str] | None:
    """The player's command line without the file: config.player's, else the first of
    PLAYERS installed, else None; ValueError if config.player's program is not installed."""
    if config.player is not None:
        program, *flags = shlex.split(config.player)
        found = shutil.which(program)
        if found is None:
            raise ValueError(f"--audio-player {config.player}: {program} is not installed")
        return [found, *flags]
    for program, flags in PLAYERS:
        found = shutil.which(program)
        if found is not None:
            return [found, *flags]
    return None


def check_speech(config: SpeechConfig) -> str | None:
    """What `make_speaker` needs, checked before anything starts: espeak-ng installed, the
    voice, rate and pitch accepted (a line synthesized), the player installed, the WAV folder
    made; ValueError in
    one line naming the option. Returns espeak-ng's path (None unless engine "espeak")."""
    if config.engine != "espeak":
        return None
    executable = shutil.which(ESPEAK)
    if executable is None:
        raise ValueError(f"--speech espeak: {ESPEAK} is not installed (Debian package"
                         f" {ESPEAK}); --speech none leaves speaking to the robot")
    with tempfile.TemporaryDirectory(prefix="taskpref-speech-") as scratch:
        wav = Path(scratch) / "check.wav"
        reason = _failure(_run(espeak_command(executable, config, "yes", wav), config.timeout_s))
        if reason is None and wav_seconds(wav) <= 0.0:
            reason = "no audio in its output"
    if reason is not None:
        raise ValueError(f"--voice {config.voice}: {ESPEAK} refuses it ({reason}); `{ESPEAK}"
                         " --voices` lists the voices")
    find_player(config)
    if config.out_dir is not None:
        try:
            config.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"--speech-out {config.out_dir}: {exc.strerror or exc}") from None
        if not os.access(config.out_dir, os.W_OK | os.X_OK):
            raise ValueError(f"--speech-out {config.out_dir}: not writable")
    return executable


def add_speech_arguments(parser: argparse.ArgumentParser, *, default: str = "espeak",
                         bare: str | None = None) -> None:
    """The voice's options, of `taskpref dialogue`, `up` and `demo`. bare: what `--speech`
    alone means (None: it needs a value)."""
    d = SpeechConfig()
    g = parser.add_argument_group("speech")
    g.add_argument("--speech", choices=ENGINES, default=default,
                   **({} if bare is None else {"nargs": "?", "const": bare}),
                   help="espeak: espeak-ng, played on this host's audio device; text: the"
                        " lines printed; none: only published on .../speech, for a robot"
                        f" that speaks with its own voice (default {default})")
    g.add_argument("--no-speech", dest="speech", action="store_const", const="none",
                   help="the same as --speech none")
    g.add_argument("--voice", default=d.voice,
                   help=f"espeak-ng voice, checked at start (`espeak-ng --voices`; default"
                        f" {d.voice})")
    g.add_argument("--rate", type=int, default=d.rate,
                   help=f"words per minute, {RATES.start}..{RATES.stop - 1} (default {d.rate})")
    g.add_argument("--pitch", type=int, default=d.pitch,
                   help=f"{PITCHES.start}..{PITCHES.stop - 1} (default {d.pitch})")
    g.add_argument("--speech-out", type=Path, default=None, metavar="DIR",
                   help="also write each line as DIR/<session>-<n>-<role>.wav (--speech"
                        " espeak)")
    players = ", ".join(" ".join([p, *f]) for p, f in PLAYERS)
    g.add_argument("--audio-player", default=None, metavar="COMMAND",
                   help="plays a WAV file, the file appended, e.g. 'aplay -D plughw:1'"
                        f" (default the first installed of: {players})")


def speech_from_args(args: argparse.Namespace) -> SpeechConfig:
    """The speech options, validated and checked against espeak-ng (ValueError)."""
    config = SpeechConfig(engine=args.speech, voice=args.voice, rate=args.rate,
                          pitch=args.pitch, out_dir=args.speech_out, player=args.audio_player)
    check_speech(config)
    return config


def make_speaker(config: SpeechConfig, *, out: TextIO | None = None
                 ) -> SilentSpeaker | TextSpeaker | EspeakSpeaker:
    """The speaker of `config`, checked first (`check_speech`)."""
    if config.engine == "none":
        return SilentSpeaker()
    if config.engine == "text":
        return TextSpeaker(out)
    executable = check_speech(config)
    player = find_player(config)
    if player is None:
        log.warning("no audio player (%s): lines are synthesized, never played",
                    ", ".join(p for p, _ in PLAYERS))
    return EspeakSpeaker(executable, config, player)
