"""The learning core of taskpref: Racca & Kyrki (HRI 2018) as a pure library.

A task's preferred order of actions is a Markov chain with a Dirichlet on the start
distribution and on every row of the transition matrix. A learner counts every observed
action (learning from demonstration), and after each action may ask one question in
context, chosen to reduce its uncertainty most, whose answer it folds back in.

The simulation around it (virtual users and teachers, seeds, experiments) is
`taskpref.services.sim`, one layer out (docs/development.md, "Layers").

    import numpy as np
    from taskpref.services.core import ExactEngine, Learner, Task

    task = Task.synthetic(5)                      # or taskpref.schemas.files.load_task(path)
    learner = Learner(task, ExactEngine(task.memberships), strategy="A",
                      rng=np.random.default_rng(0))
    turn = learner.observe(0)                     # count the action, choose a question
    print(word_question(task, turn.question))     # plain English
    reply = learner.answer(turn.question, turn.question.answers[0])  # e.g. "yes" or "either"
    learner.model.transition_mean                 # (K, K) point estimate of T

Only numpy and scipy (and threadpoolctl) are used here: no transport, no file formats.
Randomness always comes from an explicit numpy Generator.
"""

from typing import TYPE_CHECKING

from taskpref.services.core.lazy import lazy_face

if TYPE_CHECKING:  # imported when first used (services/core/lazy.py)
    from .dirichlet import entropy, fit_expected_log, kl_categorical
    from .engine import (
        ChoiceQuery,
        FrequencyQuery,
        PosteriorEngine,
        PosteriorError,
        QueryEvaluation,
    )
    from .exact_engine import ExactEngine
    from .explain import explain_lines
    from .factors import factors_from_plain, factors_to_plain
    from .learner import (
        AnswerFactor,
        Learner,
        LearnerState,
        Reply,
        Summary,
        Turn,
        Watched,
    )
    from .memberships import (
        Falling,
        Memberships,
        PiecewiseLinear,
        ProductChoice,
        Remainder,
        Rising,
        Window,
    )
    from .model import TaskModel
    from .montecarlo_engine import MonteCarloEngine
    from .options import LearnerOptions
    from .population import PopulationPrior, fit_population_prior
    from .questions import DONT_KNOW, Kind, Question, question_pool
    from .selection import PoolScores, score_pool
    from .strategies import (
        DEFAULT_CRITERION,
        PAPER_TAU,
        Criterion,
        Strategy,
        check_tau,
        tau_range,
    )
    from .task import Action, Task
    from .wording import answer_options, word_answer, word_question

__all__ = [
    "Action",
    "AnswerFactor",
    "LearnerOptions",
    "PopulationPrior",
    "factors_from_plain",
    "factors_to_plain",
    "fit_population_prior",
    "ChoiceQuery",
    "Criterion",
    "DEFAULT_CRITERION",
    "check_tau",
    "tau_range",
    "DONT_KNOW",
    "ExactEngine",
    "Falling",
    "FrequencyQuery",
    "Kind",
    "Learner",
    "LearnerState",
    "Memberships",
    "MonteCarloEngine",
    "PAPER_TAU",
    "PiecewiseLinear",
    "PoolScores",
    "PosteriorEngine",
    "PosteriorError",
    "ProductChoice",
    "Question",
    "QueryEvaluation",
    "Remainder",
    "Reply",
    "Rising",
    "Strategy",
    "Summary",
    "Task",
    "TaskModel",
    "Turn",
    "Watched",
    "Window",
    "answer_options",
    "entropy",
    "explain_lines",
    "fit_expected_log",
    "kl_categorical",
    "question_pool",
    "score_pool",
    "word_answer",
    "word_question",
]
__getattr__, __dir__ = lazy_face(__name__, __file__, __all__)
