"""The valid range of a numeric setting, declared on its field.

A field of :class:`~kix_cli.learning.config.TrainConfig` or
:class:`~kix_cli.learning.ppo.PPOConfig` states its range in its annotation, beside
its docstring, as ``envs: Annotated[int, at_least(1)] = 16``; a new field needs only
that. :mod:`kix_cli.learning.settings` checks every value against it, whether it came
from a flag, ``--set`` or ``--config``, and a value outside is one line naming the
setting, its range and the value. Floats must also be finite.
"""

from __future__ import annotations

import math
import typing
from dataclasses import dataclass
from typing import Any

# The largest seed: numpy's generators take 32 bits, and a resumed run reseeds with
# seed + updates. ``TrainConfig.seed`` and every command's ``--seed`` are checked against it.
MAX_SEED = 2**31 - 1


@dataclass(frozen=True)
class Range:
    """``low <= value <= high`` (either side may be open or absent)."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    """The low end itself is outside (``value > low``)."""

    def problem(self, value: Any) -> str | None:
        """Why ``value`` is outside, as the end of "NAME must be ...", or None."""
        if isinstance(value, float) and not math.isfinite(value):
            return f"must be a finite number{self._wanted()}"
        inside = True
        if self.low is not None:
            inside = value > self.low if self.low_open else value >= self.low
        if inside and self.high is not None:
            inside = value <= self.high
        return None if inside else f"must be {self.describe()}"

    def describe(self) -> str:
        low, high = _text(self.low), _text(self.high)
        if self.low is not None and self.high is not None and not self.low_open:
            return f"between {low} and {high}"
        parts = []
        if self.low is not None:
            parts.append(f"above {low}" if self.low_open else f"at least {low}")
        if self.high is not None:
            parts.append(f"at most {high}")
        return " and ".join(parts)

    def _wanted(self) -> str:
        return f" {self.describe()}" if self.low is not None or self.high is not None else ""


def declared_range(hint: Any) -> tuple[Any, Range | None]:
    """A field's annotation as (its type, the :class:`Range` it declares or None):
    ``Annotated[int, at_least(1)]`` is ``(int, Range(1))``, ``bool`` ``(bool, None)``."""
    if typing.get_origin(hint) is not typing.Annotated:
        return hint, None
    kind, *extras = typing.get_args(hint)
    return kind, next((extra for extra in extras if isinstance(extra, Range)), None)


def _text(value: float | None) -> str:
    if value is None:
        return ""
    return str(int(value)) if float(value).is_integer() else f"{value:g}"


def at_least(low: float) -> Range:
    """``value >= low``."""
    return Range(low=low)


def above(low: float) -> Range:
    """``value > low``."""
    return Range(low=low, low_open=True)


def between(low: float, high: float) -> Range:
    """``low <= value <= high``."""
    return Range(low=low, high=high)


def finite() -> Range:
    """Any finite number."""
    return Range()
