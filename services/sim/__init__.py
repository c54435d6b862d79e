"""Simulation around the learning core: virtual users, simulated teachers, experiments.

One layer out from `taskpref.services.core` (docs/development.md, "Layers"): the paper's
simulation experiment (section 4), the ground truths it scores against, the virtual users
that demonstrate and the teachers that answer from a truth. Pure like the core: numpy and
scipy only, randomness from explicit numpy Generators.
"""

from typing import TYPE_CHECKING

from taskpref.services.core.lazy import lazy_face

if TYPE_CHECKING:  # imported when first used (services/core/lazy.py)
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
    from .teachers import DeterministicTeacher, NoisyTeacher
    from .virtual_users import AnyOrder, Do, Maybe, OneOf, RecordedUser, User, VirtualUser

__all__ = [
    "AnyOrder",
    "DeterministicTeacher",
    "Do",
    "ExperimentConfig",
    "ExperimentResult",
    "Maybe",
    "NoisyTeacher",
    "OneOf",
    "RecordedUser",
    "SessionResult",
    "TeacherConfig",
    "User",
    "VirtualUser",
    "calibrate_tau",
    "ground_truth",
    "held_out_log_loss",
    "run_experiment",
]
__getattr__, __dir__ = lazy_face(__name__, __file__, __all__)
