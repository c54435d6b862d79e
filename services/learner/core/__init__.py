"""The learning core of taskpref: Racca & Kyrki (HRI 2018) as a pure library.

A task's preferred order of actions is a Markov chain with a Dirichlet on the start
distribution and on every row of the transition matrix. A learner counts every observed
action (learning from demonstration), and after each action may ask one question in
context, chosen to reduce its uncertainty most, whose answer it folds back in.

    import numpy as np
    from taskpref.services.learner.core import ExactEngine, Learner, Task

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

from .dirichlet import entropy, fit_expected_log, kl_categorical
from .engine import (
    ChoiceQuery,
    FrequencyQuery,
    PosteriorEngine,
    PosteriorError,
    QueryEvaluation,
)
from .exact_engine import ExactEngine
from .experiment import (
    ExperimentConfig,
    ExperimentResult,
    SessionResult,
    TeacherConfig,
    calibrate_tau,
    ground_truth,
    held_out_log_loss,
    run_experiment,
)
from .learner import (
    PAPER_TAU,
    AnswerFactor,
    Learner,
    LearnerOptions,
    LearnerState,
    Reply,
    Strategy,
    Turn,
    factors_from_plain,
    factors_to_plain,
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
from .population import PopulationPrior, fit_population_prior
from .questions import DONT_KNOW, Kind, Question, question_pool
from .selection import Criterion, PoolScores, score_pool
from .task import Action, Task
from .teachers import DeterministicTeacher, NoisyTeacher
from .virtual_users import AnyOrder, Do, Maybe, OneOf, RecordedUser, User, VirtualUser
from .wording import answer_options, word_answer, word_question

__all__ = [
    "Action",
    "AnswerFactor",
    "LearnerOptions",
    "PopulationPrior",
    "RecordedUser",
    "User",
    "factors_from_plain",
    "factors_to_plain",
    "fit_population_prior",
    "held_out_log_loss",
    "AnyOrder",
    "ChoiceQuery",
    "Criterion",
    "DONT_KNOW",
    "DeterministicTeacher",
    "Do",
    "ExactEngine",
    "ExperimentConfig",
    "ExperimentResult",
    "Falling",
    "FrequencyQuery",
    "Kind",
    "Learner",
    "LearnerState",
    "Maybe",
    "Memberships",
    "MonteCarloEngine",
    "NoisyTeacher",
    "OneOf",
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
    "SessionResult",
    "Strategy",
    "Task",
    "TaskModel",
    "TeacherConfig",
    "Turn",
    "VirtualUser",
    "Window",
    "answer_options",
    "calibrate_tau",
    "entropy",
    "fit_expected_log",
    "ground_truth",
    "kl_categorical",
    "question_pool",
    "run_experiment",
    "score_pool",
    "word_answer",
    "word_question",
]
