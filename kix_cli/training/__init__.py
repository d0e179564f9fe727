"""A ``kix train`` run: :mod:`~kix_cli.training.start` (the one way a run starts:
a :class:`RunRequest` and its rules), :mod:`~kix_cli.training.run` (networks,
optimisers, counters, checkpoints), :mod:`~kix_cli.training.stages` (skill
pretraining, the meta stage, BASE: one loop) and :mod:`~kix_cli.training.metrics`
(the CSV)."""

from kix_cli.training.run import (
    BUNDLED,
    RunCounters,
    TrainingError,
    TrainingRun,
    bundled_skills_checkpoint,
    load_for_resume,
    meta_interactions,
    seed_everything,
    variant_skills,
)
from kix_cli.training.stages import StageProgress, evaluate_skill
from kix_cli.training.start import RunRequest, RunRequestError, start_run

__all__ = [
    "BUNDLED",
    "RunCounters",
    "RunRequest",
    "RunRequestError",
    "StageProgress",
    "TrainingError",
    "TrainingRun",
    "bundled_skills_checkpoint",
    "evaluate_skill",
    "load_for_resume",
    "meta_interactions",
    "seed_everything",
    "start_run",
    "variant_skills",
]
