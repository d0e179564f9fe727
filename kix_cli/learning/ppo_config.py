"""The hyper-parameters of one PPO learner, apart from :mod:`kix_cli.learning.ppo`'s
torch code, so the settings (and ``kix --help``, which builds its flags from them)
read them without importing torch."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Annotated

from kix_cli.learning.ranges import above, at_least, between


@dataclass
class PPOConfig:
    """Hyper-parameters of one PPO learner (the paper's Table 2 names in comments)."""

    lr: Annotated[float, at_least(0)] = 2.5e-4
    """Adam learning rate ("learning rate", "meta learning rate"); 0 keeps the
    network as it starts (a warm start that only collects, a frozen level)."""
    gamma: Annotated[float, between(0, 1)] = 0.99
    """Discount ("gamma")."""
    gae_lambda: Annotated[float, between(0, 1)] = 0.95
    """GAE lambda ("gae lambda")."""
    clip: Annotated[float, above(0)] = 0.2
    """Clipping range of the probability ratio ("ppo clip")."""
    epochs: Annotated[int, at_least(1)] = 4
    """Passes over each batch ("ppo steps")."""
    minibatch_size: Annotated[int, at_least(1)] = 256
    """Samples per gradient step ("minibatch size")."""
    entropy_coef: Annotated[float, at_least(0)] = 0.01
    """Entropy bonus ("entropy coeff")."""
    value_coef: Annotated[float, at_least(0)] = 0.5
    """Value loss weight ("value coeff")."""
    max_grad_norm: Annotated[float, above(0)] = 0.5
    """Global gradient-norm clip."""
    normalize_advantages: bool = True
    """Normalise advantages per minibatch, as CleanRL does."""

    def to_dict(self) -> dict[str, float | int | bool]:
        return asdict(self)


__all__ = ["PPOConfig"]
