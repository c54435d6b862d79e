"""`taskpref bench-latency`: a short real run across processes writes latency.json and the plot;
bad options are refused before anything starts; an interrupt leaves no child behind.

No timing thresholds here: the machine is shared and noisy; only the shape of the output is checked.
"""

import argparse
import json
import math

import pytest
from taskpref.tools.bench import latency as bench_latency

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_latency.add_arguments(parser)
    return parser.parse_args(argv)


def positive(value) -> bool:
    return isinstance(value, float) and math.isfinite(value) and value > 0


@pytest.mark.processes  # the benchmark runs a router and the services
def test_short_run_writes_json_and_plot(tmp_path, capsys):
    code = bench_latency.run(parse(["--actions", "20", "--out", str(tmp_path)]))
    assert code == 0
    record = json.loads((tmp_path / "latency.json").read_text())
    assert record["action_to_question_ms.n"] == 20
    assert len(record["action_to_question_ms.runs"]) == 20
    assert len(record["turns"]) == 20
    for measure in ("action_to_question_ms", "learner_side_ms", "answer_to_model_ms"):
        for figure in ("median", "p90", "p99", "max"):
            assert positive(record[f"{measure}.{figure}"]), f"{measure}.{figure}"
        s = [record[f"{measure}.{f}"] for f in ("min", "median", "p90", "p99", "max")]
        assert s == sorted(s), measure
    # Learner A asks after every action but the end action; every answer was folded in.
    asked = record["action_to_question_ms.question_asked.n"]
    assert asked > 0 and asked + record["action_to_question_ms.no_question.n"] == 20
    assert record["answer_to_model_ms.n"] == asked
    assert all(t["reply"] in ("question_asked", "no_question:end") for t in record["turns"])
    meta = record["meta"]
    assert meta["K"] == 9 and meta["strategy"] == "A" and meta["engine"] == "exact"
    assert meta["actions"] == 20 and meta["warmup_turns"] > 0
    assert meta["missed_samples"] == 0
    for name in ("date", "cpu_count", "load_average_before", "load_average_after"):
        assert name in meta
    assert "--no-snapshots" in meta["learner_args"]
    assert (tmp_path / "latency.png").read_bytes()[:8] == PNG_SIGNATURE
    out = capsys.readouterr().out
    assert "action -> question" in out and "answer -> model update" in out
    assert str(tmp_path / "latency.json") in out and str(tmp_path / "latency.png") in out


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--actions", "0"], "--actions"),
        (["--warmup", "-1"], "--warmup"),
        (["--turn-timeout", "0"], "--turn-timeout"),
        (["--endpoint", "127.0.0.1:7447"], "--endpoint"),
        (["--robot", "a/b"], "--robot"),
    ],
)
def test_bad_option_names_it(tmp_path, argv, option):
    with pytest.raises(ValueError, match=option):
        bench_latency.run(parse([*argv, "--out", str(tmp_path), "--quiet"]))
    assert not (tmp_path / "children.log").exists()  # refused before anything started


@pytest.mark.processes  # the benchmark runs a router and the services
def test_interrupt_stops_the_children(tmp_path, monkeypatch):
    """Ctrl-C during the first turn: the router and the learner are stopped all the same."""
    seen = []
    original_ready = bench_latency._Client.wait_ready

    def ready(self):
        original_ready(self)
        seen.extend(self.harness.sup.children)

    def interrupted(self, player):
        raise KeyboardInterrupt

    monkeypatch.setattr(bench_latency._Client, "wait_ready", ready)
    monkeypatch.setattr(bench_latency._Client, "turn", interrupted)
    with pytest.raises(KeyboardInterrupt):
        bench_latency.run(parse(["--actions", "5", "--out", str(tmp_path), "--quiet"]))
    assert [c.name for c in seen] == ["router", "learner"]
    assert all(c.process.poll() is not None for c in seen), "a child outlived the run"


def test_demonstrations_are_the_ones_capture_plays():
    from itertools import islice

    from taskpref.schemas.files import default_task_path, default_user_paths, load_task, load_users
    from taskpref.services.capture.service import demonstrations

    task = load_task(default_task_path())
    for user in load_users(default_user_paths(), task):
        stream = bench_latency._demo_stream(task, user, 3)
        assert list(islice(stream, 12)) == demonstrations(task, user, 3, 12)
