""""What have you learned?" in words: what was seen, how sure, what would still be asked."""

import numpy as np
from taskpref.schemas.files import default_task_path, load_task
from taskpref.services.core import TaskModel
from taskpref.services.core.explain import (
    NOTHING_YET,
    explain,
    explain_lines,
    observed_counts,
)

TASK = load_task(default_task_path())


def _demos(*texts: str) -> list[list[int]]:
    return [[TASK.index(a) for a in text.split()] for text in texts]


def _learned(demos: list[list[int]]) -> TaskModel:
    model = TaskModel.from_prior(TASK)
    for d in demos:
        model.observe_demonstration(d)
    return model


def test_three_demonstrations_that_all_start_with_bread_are_said_as_seen():
    demos = _demos("bread butter ham cheese serve", "bread butter salami cheese serve",
                   "bread mayo ham tomato serve")
    lines = explain_lines(TASK, _learned(demos), observed_counts(TASK, demos))
    assert lines == [
        "You started by taking the bread every time so far (3 of 3).",
        "After taking the bread, you spread butter 2 of 3 times and spread mayo once.",
        "After spreading butter, you add ham once and add salami once.",
        "After spreading mayo, you add ham the one time I saw (1 of 1).",
        "After adding ham, you add cheese once and add tomato once.",
        "After adding salami, you add cheese the one time I saw (1 of 1).",
        "After adding cheese, you serve the sandwich every time so far (2 of 2).",
        "After adding tomato, you serve the sandwich the one time I saw (1 of 1).",
        "I have not seen yet what you do after adding lettuce.",
        # a uniform prior over 9 actions: 3 of 3 is a posterior mean of 4/12, not sure yet
        "I would still ask you how you start and what you do after spreading butter,"
        " adding ham or spreading mayo (and 4 more).",
    ]
    assert explain(TASK, _learned(demos), observed_counts(TASK, demos)).startswith(
        "You started by taking the bread every time so far (3 of 3). After taking the bread,")


def test_how_sure_follows_the_posterior_answers_included():
    demos = _demos("bread butter serve", "bread butter serve")
    model = _learned(demos)
    counts = observed_counts(TASK, demos)
    lines = explain_lines(TASK, model, counts)
    assert "After spreading butter, you serve the sandwich every time so far (2 of 2)." in lines
    # answers (here: as if told "always") raise the posterior, not the counts
    model.transitions[TASK.index("butter")][TASK.index("serve")] = 40.0
    model.start[TASK.index("bread")] = 12.0
    lines = explain_lines(TASK, model, counts)
    assert ("After spreading butter, you serve the sandwich every time so far (2 of 2),"
            " and I am sure of it (83%).") in lines
    assert lines[0] == ("You started by taking the bread every time so far (2 of 2),"
                        " and I am fairly sure of it (60%).")
    assert lines[-1] == "I would still ask you what you do after taking the bread."


def test_nothing_seen_says_so_and_without_counts_the_evidence_is_read_off_the_model():
    assert explain_lines(TASK, TaskModel.from_prior(TASK)) == [NOTHING_YET]
    demos = _demos("bread ham serve")
    model = _learned(demos)
    assert explain_lines(TASK, model) == explain_lines(TASK, model, observed_counts(TASK, demos))


def test_a_long_row_names_the_most_seen_first_and_sums_the_rest():
    demos = _demos(*["bread butter serve"] * 3, "bread mayo serve", "bread ham serve",
                   "bread salami serve")
    lines = explain_lines(TASK, _learned(demos), observed_counts(TASK, demos), max_items=2)
    assert lines[1] == ("After taking the bread, you spread butter 3 of 6 times, spread mayo"
                        " once and something else twice.")
    np.testing.assert_array_equal(observed_counts(TASK, demos).start[TASK.index("bread")], 6)
