"""`taskpref simulate` end to end on a tiny run: exit codes, results.json, the plot, bad input."""

import json
import math

import pytest
from taskpref.schemas.files import default_task_path, default_user_paths
from taskpref.tools.cli import main
from tiers import slow

TWO_USERS = [str(p) for p in default_user_paths()[:2]]
TINY = ["--demos", "3", "--seeds", "1", "--quiet", "--jobs", "1"]


def simulate(out, *extra, users=TWO_USERS) -> int:
    return main(["simulate", *TINY, "--users", *users, "--out", str(out), *extra])


@pytest.fixture(scope="module")
@slow  # a whole (tiny) simulation run
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("simulate")
    code = simulate(out)
    return code, out


def test_tiny_run_exits_cleanly(tiny_run):
    code, _ = tiny_run
    assert code == 0


def test_results_json_has_every_learner(tiny_run):
    _, out = tiny_run
    data = json.loads((out / "results.json").read_text())
    assert set(data["learners"]) == {"P", "A", "R", "T"}
    for learner, s in data["learners"].items():
        for key in ("kl_mean", "kl_sd", "questions_mean"):
            assert len(s[key]) == 3, (learner, key)
        assert all(math.isfinite(x) and x > 0 for x in s["kl_mean"]), learner
        assert set(s["per_user"]) == {"classic", "deli"}
    assert data["learners"]["P"]["questions_mean"] == [0.0, 0.0, 0.0]
    for learner, s in data["learners"].items():  # the prediction score, without a truth
        assert len(s["hit_rate_mean"]) == 3 and all(0 <= h <= 1 for h in s["hit_rate_mean"])
        assert all(x > 0 for x in s["log_loss_mean"]), learner
    assert data["learners"]["P"]["hit_rate_mean"][0] == 0.0  # the prior foresees nothing
    assert all(q > 0 for q in data["learners"]["A"]["questions_mean"])
    assert isinstance(data["tau"], float)
    assert data["config"]["demos"] == 3 and data["config"]["tau"] == "calibrate"
    assert {"paper", "claims", "elapsed_s"} <= set(data)
    assert all(c["holds"] in (True, False, None) for c in data["claims"].values())


def test_plot_is_a_png(tiny_run):
    _, out = tiny_run
    png = out / "kl_curves.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 10_000


@pytest.mark.slow
def test_criterion_both_adds_mutual_information_learners(tmp_path):
    assert simulate(tmp_path, "--criterion", "both", "--learners", "A,T") == 0
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data["learners"]) == {"A", "T", "A-MI", "T-MI"}
    assert all(len(s["kl_mean"]) == 3 for s in data["learners"].values())
    assert isinstance(data["tau_mi"], float)


def test_bad_learner_is_a_usage_error(tmp_path, capsys):
    assert simulate(tmp_path, "--learners", "P,X") == 2
    err = capsys.readouterr().err
    assert "--learners" in err and "X" in err
    assert not (tmp_path / "results.json").exists()


def test_bad_user_file_is_named(tmp_path, capsys):
    bad = tmp_path / "broken.toml"
    bad.write_text(default_user_paths()[0].read_text().replace("p = 0.3", "p = 1.5"))
    assert simulate(tmp_path / "out", users=[str(bad)]) == 2
    assert str(bad) in capsys.readouterr().err


@pytest.mark.slow
def test_breakfast_runs_every_activity_with_held_out_log_loss(tmp_path, capsys):
    assert main(["simulate", *TINY, "--breakfast", "--learners", "P,A,T", "--out",
                 str(tmp_path)]) == 0
    data = json.loads((tmp_path / "results.json").read_text())
    per_user = data["learners"]["A"]["per_user"]
    assert set(per_user) == {f"breakfast-{a}" for a in
                             ("sandwich", "coffee", "tea", "cereals", "milk")}
    for s in data["learners"].values():
        assert len(s["held_out_log_loss_mean"]) == 3
        assert all(math.isfinite(x) and x > 0 for x in s["held_out_log_loss_mean"])
    assert set(data["tau"]) == set(per_user)
    assert data["learners"]["A"]["versus_passive"]["held_out_log_loss_mean"]["worse"] is not None
    out = capsys.readouterr().out
    assert "LL@1" in out and "reaches P@3" in out


@pytest.mark.slow
def test_paper_and_learner_options_reach_the_learner(tmp_path):
    assert simulate(tmp_path / "paper", "--paper", "--learners", "A") == 0
    paper = json.loads((tmp_path / "paper" / "results.json").read_text())
    assert paper["config"]["learner_options"] == {
        "answer_model": "project", "skip_answered": False, "skip_done": False,
        "plausibility_floor": 0.0, "context_penalty": 0.0, "review_questions": 0,
        "step_questions": 1, "answer_weight": 1.0, "adverbs": None, "choices": True,
        "how_often": False, "again": "none", "scope": "context", "denial_risk": 1.0,
        "min_gain": 0.0}
    assert simulate(tmp_path / "ours", "--learners", "A") == 0
    ours = json.loads((tmp_path / "ours" / "results.json").read_text())
    assert ours["config"]["learner_options"]["answer_model"] == "factors"
    assert paper["learners"]["A"]["kl_mean"] != ours["learners"]["A"]["kl_mean"]


def test_breakfast_with_task_is_a_usage_error(tmp_path, capsys):
    assert simulate(tmp_path, "--breakfast") == 2
    assert "--breakfast" in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.parametrize("prior", ["0.02", "0.001", "1e-4", "1000"])
def test_a_task_of_small_priors_is_learned(tmp_path, prior):
    """Every prior the task format takes: the active learner asks and learns at each
    (0.02 crashed its first question once; docs/learning.md, "Priors")."""
    text = default_task_path().read_text().replace("default = 1.0", f"default = {prior}", 1)
    task = tmp_path / "small.toml"
    task.write_text(text)
    assert simulate(tmp_path, "--task", str(task), "--learners", "A", users=TWO_USERS[:1]) == 0
    a = json.loads((tmp_path / "results.json").read_text())["learners"]["A"]
    assert all(q > 0 for q in a["questions_mean"])
    assert all(math.isfinite(x) and x > 0 for x in a["kl_mean"])


def test_a_prior_the_fit_cannot_take_is_refused_in_one_line(tmp_path, capsys):
    text = default_task_path().read_text().replace("default = 1.0", "default = 1e-5", 1)
    task = tmp_path / "tiny.toml"
    task.write_text(text)
    assert simulate(tmp_path, "--task", str(task)) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert str(task) in line and "$.priors.default" in line and "from 0.0001 to 1000" in line
