"""`taskpref bench-sessions`: a tiny real run (a router, then 1 and 2 learner processes, a
few virtual users) writes sessions.json and the plot; bad options are refused before
anything starts.

No timing thresholds: the machine is shared and noisy; the shape of the output and figures
that must hold on any machine (orders of statistics, counts that add up) are checked.
"""

import argparse
import json
import math

import pytest
from taskpref.services.learner.ring import owner
from taskpref.tools.bench import sessions as bench_sessions

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_sessions.add_arguments(parser)
    return parser.parse_args(argv)


def positive(x) -> bool:
    return isinstance(x, int | float) and math.isfinite(x) and x > 0


@pytest.mark.processes  # the benchmark runs a router and the services
def test_tiny_run_writes_json_and_plot(tmp_path, capsys):
    code = bench_sessions.run(parse([
        "--sessions", "3", "--full-speed-sessions", "3", "--learners", "1,2",
        "--duration", "4", "--warmup", "0.5", "--pace", "0.5", "--demos", "1",
        "--out", str(tmp_path), "--quiet"]))
    assert code == 0
    record = json.loads((tmp_path / "sessions.json").read_text())
    runs = record["runs"]
    assert [(r["learners"], r["mode"], r["sessions"]) for r in runs] == [
        (1, "people", 3), (1, "full", 3), (2, "people", 3), (2, "full", 3)]
    for r in runs:
        s = r["action_to_question_ms"]
        assert s["n"] > 0 and r["turns"] > 0, r
        assert 0 < s["median"] <= s["p90"] <= s["p99"] <= s["max"], s
        assert positive(r["turns_per_s"]) and positive(r["sessions_per_s_from_turns"])
        assert r["turns_per_session"] == pytest.approx(r["turns_per_s"]
                                                       / r["sessions_per_s_from_turns"])
        assert r["sessions_started"] >= r["sessions"]
        # every session started is one learner's, by its name
        assert sum(r["sessions_per_learner"].values()) == r["sessions_started"]
        assert set(r["sessions_per_learner"]) == ({"main"} if r["learners"] == 1
                                                  else {"main", "l2"})
        assert len(r["rss_mb_before"]) == len(r["rss_mb_after"]) == r["learners"]
        assert all(positive(x) for x in r["rss_mb_before"] + r["rss_mb_after"])
        assert r["live_sessions_after"] == 0  # every session ended was archived
        assert len(r["load_before"]) == len(r["load_after"]) == 3
    full = [r for r in runs if r["mode"] == "full"]
    assert all(r["sessions_finished"] > 0 and positive(r["sessions_per_s"]) for r in full)
    summary = record["summary"]
    assert set(summary["people_pace"]["3"]) == {"1", "2"}
    assert set(summary["full_speed"]) == {"1", "2"}
    assert positive(summary["full_speed_ratio_2_to_1"])
    assert record["meta"]["config"]["learners"] == [1, 2]
    assert (tmp_path / "sessions.png").read_bytes()[:8] == PNG_SIGNATURE
    out = capsys.readouterr().out
    assert str(tmp_path / "sessions.json") in out and str(tmp_path / "sessions.png") in out


def test_the_session_names_of_a_run_spread_over_two_learners():
    names = [f"r0-u{i}-0" for i in range(100)]
    share = sum(owner(n, {"main", "l2"}) == "main" for n in names)
    assert 30 <= share <= 70  # rendezvous hashing spreads names evenly (here 100 of them)


@pytest.mark.parametrize(("argv", "message"), [
    (["--sessions", "x"], "--sessions"),
    (["--learners", "0"], "learners"),
    (["--duration", "2", "--warmup", "3"], "warmup_s"),
    (["--sessions", "", "--full-speed-sessions", "0"], "nothing to run"),
])
def test_bad_options_are_refused_before_anything_starts(argv, message):
    with pytest.raises(ValueError, match=message):
        bench_sessions.config_from_args(parse(argv))


def test_an_unknown_user_is_refused():
    with pytest.raises(ValueError, match="--user nobody: not one of"):
        bench_sessions.config_from_args(parse(["--user", "nobody"]))
