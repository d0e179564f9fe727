"""What every learner reports: running statistics over its most recent experience.

One class for BASE, skill pretraining and the meta stage. Episodes carry their
return, success and length (and the meta level's return, for KIX); the meta stage
also records each skill phase's outcome and each meta decision's interaction,
success and low-level steps. A collector in another process records into its own
:class:`RunStats` and sends :meth:`~RunStats.drain`'s events, which the learner
:meth:`~RunStats.replay`\\ s, so the learner's windows are the same whichever
collector played the episodes.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from kix_cli.interaction.recommender import EXPLORE


class RunStats:
    """Windows of the last ``window`` episodes, phases and decisions (per skill and
    interaction), and the events added since the last :meth:`drain`."""

    def __init__(self, window: int = 200) -> None:
        self.window = window
        self.returns: deque[float] = deque(maxlen=window)
        self.successes: deque[float] = deque(maxlen=window)
        self.lengths: deque[int] = deque(maxlen=window)
        self.meta_returns: deque[float] = deque(maxlen=window)
        self.skill_outcomes: dict[str, deque[float]] = {}
        # Meta decisions per interaction: (succeeded, low-level steps it took).
        self.decisions: dict[str, deque[tuple[bool, int]]] = {}
        self.episodes = 0
        # What was added since the last drain() (a rollout process sends it on).
        self.finished: list[tuple[str, Any]] = []

    def add_episode(
        self,
        episode_return: float,
        success: bool,
        length: int,
        meta_return: float | None = None,
    ) -> None:
        """A finished episode (``meta_return``: the meta level's, for KIX agents)."""
        item = (float(episode_return), bool(success), int(length), meta_return)
        self.finished.append(("episode", item))
        self.episodes += 1
        self.returns.append(item[0])
        self.successes.append(float(item[1]))
        self.lengths.append(item[2])
        if meta_return is not None:
            self.meta_returns.append(float(meta_return))

    def add_outcome(self, skill: str, success: bool) -> None:
        """A skill phase of the task's episodes ended, in success or not."""
        self.finished.append(("outcome", (skill, bool(success))))
        outcomes = self.skill_outcomes.setdefault(skill, deque(maxlen=self.window))
        outcomes.append(float(success))

    def add_decision(self, interaction: str, success: bool, steps: int) -> None:
        """A meta decision ended: its interaction, success and low-level steps."""
        self.finished.append(("decision", (interaction, bool(success), int(steps))))
        made = self.decisions.setdefault(interaction, deque(maxlen=self.window))
        made.append((bool(success), int(steps)))

    def drain(self) -> list[tuple[str, Any]]:
        """The events added since the last call."""
        finished, self.finished = self.finished, []
        return finished

    def replay(self, events: list[tuple[str, Any]]) -> None:
        """Add what another collector's statistics drained, in order."""
        for kind, item in events:
            if kind == "episode":
                self.add_episode(*item)
            elif kind == "decision":
                self.add_decision(*item)
            else:
                self.add_outcome(*item)

    def to_dict(self) -> dict[str, Any]:
        """The windows, JSON-ready. A checkpoint carries them, so a resumed run's
        success and return figures go on over the same recent episodes instead of
        restarting from an empty window (which fills first with the short, successful
        episodes and reads high)."""
        return {
            "window": self.window,
            "returns": list(self.returns),
            "successes": list(self.successes),
            "lengths": list(self.lengths),
            "meta_returns": list(self.meta_returns),
            "skill_outcomes": {name: list(values) for name, values in self.skill_outcomes.items()},
            "decisions": {
                name: [[ok, steps] for ok, steps in made] for name, made in self.decisions.items()
            },
        }

    def load_dict(self, state: dict[str, Any]) -> None:
        """Fill the windows from :meth:`to_dict`'s output (the last ``window`` of each
        kept). ``ValueError`` if it is malformed; the windows are then left as they were."""
        window = self.window
        try:
            returns = [float(v) for v in state["returns"]][-window:]
            successes = [float(v) for v in state["successes"]][-window:]
            lengths = [int(v) for v in state["lengths"]][-window:]
            meta_returns = [float(v) for v in state["meta_returns"]][-window:]
            outcomes = {
                str(name): [float(v) for v in values][-window:]
                for name, values in state["skill_outcomes"].items()
            }
            decisions = {
                str(name): [(bool(ok), int(steps)) for ok, steps in made][-window:]
                for name, made in state["decisions"].items()
            }
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            what = f"{type(error).__name__}: {error}"
            raise ValueError(f"malformed statistics window ({what})") from None
        self.returns = deque(returns, maxlen=window)
        self.successes = deque(successes, maxlen=window)
        self.lengths = deque(lengths, maxlen=window)
        self.meta_returns = deque(meta_returns, maxlen=window)
        self.skill_outcomes = {k: deque(v, maxlen=window) for k, v in outcomes.items()}
        self.decisions = {k: deque(v, maxlen=window) for k, v in decisions.items()}

    def summary(self) -> dict[str, float]:
        """Means over the windows (NaN where nothing was recorded yet); per skill its
        in-situ success; per interaction how often its decisions failed, the steps a
        failed one cost and the steps per decision (exploring: only its steps)."""

        def mean(values: Any) -> float:
            return float(np.mean(values)) if len(values) else float("nan")

        out = {
            "success_rate": mean(self.successes),
            "mean_return": mean(self.returns),
            "mean_length": mean(self.lengths),
        }
        if self.meta_returns:
            out["meta_return"] = mean(self.meta_returns)
        for name, outcomes in sorted(self.skill_outcomes.items()):
            out[f"skill_success/{name}"] = mean(outcomes)
        for name, made in sorted(self.decisions.items()):
            out[f"interaction_steps/{name}"] = float(np.mean([steps for _, steps in made]))
            if name == EXPLORE:
                continue
            failed = [steps for ok, steps in made if not ok]
            out[f"interaction_failed/{name}"] = len(failed) / len(made)
            out[f"failed_steps/{name}"] = float(np.mean(failed)) if failed else 0.0
        return out


__all__ = ["RunStats"]
