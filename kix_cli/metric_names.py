"""The names of the metrics a run logs (its CSV, TensorBoard), CleanRL's where CleanRL
has one: ``charts/episodic_return``, ``charts/episodic_length``, ``charts/SPS`` and
``charts/learning_rate``, beside kix's own ``charts/success_rate``, ``losses/*`` and
the meta level's ``charts/skill_success/*``. Older runs wrote the names on the left
of :data:`RENAMED`; readers map them (:func:`current_name`)."""

from __future__ import annotations

RENAMED = {
    "charts/mean_return": "charts/episodic_return",
    "charts/mean_length": "charts/episodic_length",
    "charts/fps": "charts/SPS",
}


def current_name(metric: str) -> str:
    """Today's name of a metric an older run may have logged under another."""
    return RENAMED.get(metric, metric)
