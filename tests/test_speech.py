"""The robot's voice with espeak-ng itself (the Debian package) and sox.

1. Each line is written as a WAV file whose duration sox reads (`soxi -D`): longer lines
   and slower rates last longer.
2. A line is reported spoken only when a player made a sound: with no audio device (an ALSA
   device that does not exist) it is not, with ALSA's null device it is; the WAV file is
   written either way.
3. A bad voice, rate or pitch is one line, exit code 2, before anything starts.
4. `taskpref demo --speech espeak --speech-out DIR` with no audio device: one WAV file per
   Utterance of the recording, and no Utterance marked spoken.
5. Speech holds nothing up: with a player that waits for the test's word before playing
   (then sox's play into ALSA's null device), the dialogue process answers the question
   being said and the next one; the lines are played one at a time, in order, each
   Utterance published once its player exited 0. Stopped while a line plays, the dialogue
   finishes it, publishes the line left waiting unspoken, and exits 0. A full backlog is a
   line published unspoken at once, counted.
"""

from __future__ import annotations

import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import decoded_messages, free_endpoint
from system_support import TASK_PATH
from taskpref.schemas.files import load_task
from taskpref.schemas.messages import AnswerGiven, AnswerOption, QuestionAsked, Utterance
from taskpref.services.core.questions import question_pool
from taskpref.services.core.wording import answer_options, word_question
from taskpref.services.dialogue import speech
from taskpref.services.dialogue.voice import Line, SpeechThread
from taskpref.services.kit.bus import MessageWriter

LINE = "After taking the bread, do you always spread butter?"
# sox's play through ALSA: a device that does not exist, and the one that discards the audio
NO_DEVICE = {"AUDIODRIVER": "alsa", "AUDIODEV": "taskpref_no_such_device"}
NULL_DEVICE = {"AUDIODRIVER": "alsa", "AUDIODEV": "null"}

# Every test here runs espeak-ng (and sox) as processes, most through the dialogue's speaker.
pytestmark = pytest.mark.processes


def soxi_seconds(path: Path) -> float:
    done = subprocess.run(["soxi", "-D", str(path)], capture_output=True, text=True,
                          check=True, timeout=30)
    return float(done.stdout)


def speaker(out_dir: Path, **options) -> speech.EspeakSpeaker:
    config = speech.SpeechConfig("espeak", out_dir=out_dir, player="play -q", **options)
    made = speech.make_speaker(config)
    assert isinstance(made, speech.EspeakSpeaker)
    return made


def test_each_line_is_a_wav_file_as_long_as_its_words(tmp_path, monkeypatch):
    monkeypatch.setenv("AUDIODRIVER", NO_DEVICE["AUDIODRIVER"])
    monkeypatch.setenv("AUDIODEV", NO_DEVICE["AUDIODEV"])
    with speaker(tmp_path / "normal", voice="en-us") as s:
        s.say("Okay!", "s1-0001-feedback")
        s.say(LINE, "s1-0002-question")
        s.say(LINE, "s1-0002-question")  # the same name again: a new file, none replaced
    with speaker(tmp_path / "slow", rate=80) as s:
        s.say(LINE, "slow")
    with speaker(tmp_path / "fast", rate=400, pitch=90) as s:
        s.say(LINE, "fast")
    normal = sorted(p.name for p in (tmp_path / "normal").iterdir())
    assert normal == ["s1-0001-feedback.wav", "s1-0002-question.2.wav", "s1-0002-question.wav"]
    short = soxi_seconds(tmp_path / "normal" / "s1-0001-feedback.wav")
    long = soxi_seconds(tmp_path / "normal" / "s1-0002-question.wav")
    slow, fast = soxi_seconds(tmp_path / "slow" / "slow.wav"), soxi_seconds(
        tmp_path / "fast" / "fast.wav")
    print(f"Okay! {short:.2f} s; the question {long:.2f} s; at 80 wpm {slow:.2f} s,"
          f" at 400 wpm {fast:.2f} s")
    assert 0.2 < short < long and fast < long < slow
    assert speech.wav_seconds(tmp_path / "normal" / "s1-0002-question.wav") == pytest.approx(
        long, abs=0.01)


@pytest.mark.parametrize("device, spoken", [(NO_DEVICE, False), (NULL_DEVICE, True)])
def test_a_line_is_spoken_only_when_a_device_took_the_audio(tmp_path, monkeypatch, device,
                                                             spoken):
    for name, value in device.items():
        monkeypatch.setenv(name, value)
    with speaker(tmp_path) as s:
        assert s.say(LINE, "line") is spoken
        assert s.failures == {"synthesis": 0, "playing": 0 if spoken else 1}
    assert soxi_seconds(tmp_path / "line.wav") > 1.0  # written either way


def test_a_wav_folder_gone_is_a_line_not_spoken_and_the_speaker_goes_on(tmp_path,
                                                                        monkeypatch):
    monkeypatch.setenv("AUDIODRIVER", NULL_DEVICE["AUDIODRIVER"])
    monkeypatch.setenv("AUDIODEV", NULL_DEVICE["AUDIODEV"])
    with speaker(tmp_path / "wav") as s:
        assert s.say("Okay!", "first") is True
        shutil.rmtree(tmp_path / "wav")
        assert s.say("Okay!", "second") is False
        assert s.failures["synthesis"] == 1
        (tmp_path / "wav").mkdir()
        assert s.say("Okay!", "third") is True
    assert sorted(p.name for p in (tmp_path / "wav").iterdir()) == ["third.wav"]


def test_espeak_ng_alone_exits_0_without_a_device(tmp_path):
    """Why its exit code cannot say whether a sound was made (what the player's does)."""
    env = dict(os.environ, **NO_DEVICE)
    done = subprocess.run(["espeak-ng", "-v", "en", "Okay"], capture_output=True, env=env,
                          timeout=30)
    played = subprocess.run(["play", "-q", str(_wav(tmp_path))], capture_output=True, env=env,
                            timeout=30)
    assert done.returncode == 0 and played.returncode != 0


def _wav(tmp_path: Path) -> Path:
    with speaker(tmp_path, voice="en") as s:
        s.say("Okay", "probe")
    return tmp_path / "probe.wav"


VOICE_REFUSED = ("--voice xx-nosuch: espeak-ng refuses it (exit code 1: Error: The specified"
                 " espeak-ng voice does not exist.)")


@pytest.mark.parametrize("command, option, value, words", [
    ("dialogue", "--voice", "xx-nosuch", VOICE_REFUSED),
    ("demo", "--voice", "xx-nosuch", VOICE_REFUSED),
    ("dialogue", "--rate", "500", "--rate 500: must be 80..450 words per minute"),
    ("demo", "--pitch", "-1", "--pitch -1: must be 0..99"),
    ("dialogue", "--audio-player", "nosuch-player",
     "--audio-player nosuch-player: nosuch-player is not installed"),
])
def test_a_bad_voice_rate_or_pitch_is_one_line_before_anything_starts(tmp_path, command,
                                                                      option, value, words):
    done = subprocess.run(
        [sys.executable, "-m", "taskpref.tools.cli", command, "--speech", "espeak", option,
         value, "--robot", "bad-voice", *(["--endpoint", free_endpoint()]
                                          if command == "demo" else [])],
        cwd=tmp_path, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert done.returncode == 2, done.stderr
    assert done.stderr.startswith(f"taskpref {command}: error: {words}")
    assert done.stderr.count("\n") == 1 and done.stdout == ""
    assert list(tmp_path.iterdir()) == []  # nothing started, nothing written


def test_the_demo_writes_each_line_and_none_is_spoken_without_a_device(tmp_path):
    env = dict(os.environ, PYTHONUNBUFFERED="1", **NO_DEVICE)
    done = subprocess.run(
        [sys.executable, "-m", "taskpref.tools.cli", "demo", "--endpoint",
         free_endpoint(), "--robot", "speaks", "--session", "voice",
         "--demos", "2", "--dashboard", "none", "--speech", "espeak", "--voice", "en-us",
         "--rate", "190", "--pitch", "40", "--speech-out", "wav", "--audio-player", "play -q"],
        cwd=tmp_path, capture_output=True, text=True, timeout=180, env=env,
        stdin=subprocess.DEVNULL)
    assert done.returncode == 0, done.stdout + done.stderr
    (recording,) = (tmp_path / "out" / "demos" / "voice").glob("*.mcap")
    utterances = [m for topic, m in decoded_messages(recording) if topic.endswith("/speech")]
    assert utterances and all(isinstance(u, Utterance) for u in utterances)
    assert [u.spoken for u in utterances] == [False] * len(utterances)
    wavs = sorted((tmp_path / "wav").glob("voice-*.wav"))
    roles = sorted(p.stem.split("-")[-1] for p in wavs)
    assert roles == sorted(u.role for u in utterances), (roles, utterances)
    seconds = [soxi_seconds(p) for p in wavs]
    print(f"{len(wavs)} lines, {sum(seconds):.1f} s of speech, the shortest {min(seconds):.2f} s")
    assert min(seconds) > 0.2
    assert "espeak-ng voice 'en-us', rate 190, pitch 40" in done.stdout + done.stderr
    assert "playing failed" in done.stdout + done.stderr  # said once, in the dialogue's log


# -- 5. speech on a thread of its own ------------------------------------------------------


class GatedPlayer:
    """An audio player script that logs each line it is given (start n / end n) and plays
    the n-th one, with sox's play, once the test opens its gate: `open` (every line) or
    `open-<n>`. Two lines at once are logged as `overlap`."""

    def __init__(self, directory: Path):
        self.dir = directory
        self.dir.mkdir()
        self.log = directory / "log"
        self.log.touch()
        self.path = directory / "player"
        self.path.write_text(f"""#!/bin/sh
d='{directory}'
mkdir "$d/busy" 2>/dev/null || echo overlap >> "$d/log"
n=$(( $(grep -c '^start' "$d/log") + 1 ))
echo "start $n" >> "$d/log"
while [ ! -e "$d/open" ] && [ ! -e "$d/open-$n" ]; do sleep 0.05; done
play -q "$1"
rc=$?
echo "end $n $rc" >> "$d/log"
rmdir "$d/busy"
exit $rc
""")
        self.path.chmod(self.path.stat().st_mode | stat.S_IXUSR)

    def open(self, n: int | None = None) -> None:
        (self.dir / ("open" if n is None else f"open-{n}")).touch()

    def close(self) -> None:
        (self.dir / "open").unlink(missing_ok=True)

    def lines(self) -> list[str]:
        return self.log.read_text().splitlines()

    def wait_for(self, line: str, timeout_s: float = 60.0) -> None:
        deadline = time.monotonic() + timeout_s
        while line not in self.lines():
            assert time.monotonic() < deadline, f"player: no {line!r} in {self.lines()}"
            time.sleep(0.05)


def test_a_full_backlog_is_a_line_published_unspoken_at_once(tmp_path, monkeypatch):
    for name, value in NULL_DEVICE.items():
        monkeypatch.setenv(name, value)
    player = GatedPlayer(tmp_path / "player")
    config = speech.SpeechConfig("espeak", player=str(player.path))
    lines = [Line("s1", f"Line {n}.", "info", None, f"s1-{n:04d}-info") for n in range(1, 5)]
    with SpeechThread(speech.make_speaker(config), backlog=2) as voice:
        voice.say(lines[0])
        player.wait_for("start 1")  # being said: two more wait, the fourth finds no room
        for line in lines[1:]:
            voice.say(line)
        assert voice.said() == [(lines[3], False)] and voice.unsaid == 1
        player.open()
        said = []
        while len(said) < 3:
            said += voice.said()
            time.sleep(0.05)
    assert said == [(line, True) for line in lines[:3]]
    assert player.lines() == ["start 1", "end 1 0", "start 2", "end 2 0", "start 3", "end 3 0"]


def question_fields(task, n: int) -> dict:
    q = question_pool(task, task.index("bread"), task.index("butter"))[n]
    ids = task.ids
    return dict(
        question_id=f"q{n + 1}", demo=0, step=1, kind=q.kind.value, text=word_question(task, q),
        options=[AnswerOption(answer=a, text=t) for a, t in answer_options(task, q)],
        pre=None if q.pre is None else ids[q.pre], post=None if q.post is None else ids[q.post],
        adverb=q.adverb, choices=[] if q.choices is None else [ids[c] for c in q.choices],
    )


def test_the_dialogue_answers_while_a_line_is_still_being_played(system, tmp_path,
                                                                 monkeypatch):
    for name, value in NULL_DEVICE.items():
        monkeypatch.setenv(name, value)  # the dialogue's own environment: a player is heard
    player = GatedPlayer(tmp_path / "player")
    dialogue = system.start_dialogue(0, "--speech", "espeak", "--audio-player",
                                     str(player.path), "--speech-out", str(tmp_path / "wav"))
    keys = system.keys("s1")
    answers = system.collect("s1", "answer")
    utterances = system.collect("s1", "speech")
    learner = MessageWriter(system.bus, publisher="learner")
    task = load_task(TASK_PATH)

    def ask(n: int) -> None:
        learner.send(keys.question, QuestionAsked, "s1", **question_fields(task, n))

    def answered(qid: str) -> None:
        answers.wait_until(lambda ms: any(isinstance(m, AnswerGiven) and m.question_id == qid
                                          for m in ms), 60, f"the answer to {qid}")

    ask(0)
    answered("q1")
    player.wait_for("start 1")
    ask(1)  # the next message, while the first question is still being played
    answered("q2")
    assert player.lines() == ["start 1"] and utterances.messages == []
    player.open()
    said = utterances.wait_until(lambda ms: len(ms) >= 2, 60, "both questions said")
    assert [(u.question_id, u.role, u.spoken) for u in said] == [("q1", "question", True),
                                                                ("q2", "question", True)]
    assert player.lines() == ["start 1", "end 1 0", "start 2", "end 2 0"]

    player.close()  # the third line waits to be played; the fourth waits behind it
    ask(2)
    player.wait_for("start 3")
    ask(3)
    answered("q4")
    dialogue.signal(signal.SIGTERM)
    dialogue.wait_for_line("stopping once the line being said is finished", 60.0)
    player.open(3)
    assert dialogue.wait(60) == 0, dialogue.tail()
    said = utterances.wait_until(lambda ms: len(ms) >= 4, 60, "the last lines published")
    assert [(u.question_id, u.spoken) for u in said[2:]] == [("q3", True), ("q4", False)]
    assert player.lines()[-2:] == ["start 3", "end 3 0"]  # the fourth never begun
    assert "waiting when the voice stopped: 1" in dialogue.output()
    wavs = sorted(p.name for p in (tmp_path / "wav").iterdir())
    assert wavs == ["s1-0001-question.wav", "s1-0002-question.wav", "s1-0003-question.wav"]
