"""The skill-policy network spec: an architecture name plus a JSON config.

The spec is torch-free so that listing skills never imports torch; only
:meth:`PolicySpec.build` does. The default architecture ``kix-cnn`` is the paper's
interaction policy (see :mod:`kix_registry.nets`); a plugin may add others through the
``register_architectures`` hook.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kix_registry.errors import UserError

DEFAULT_ARCH = "kix-cnn"
VIEW_SIZE = 7
# MiniGrid's actions: left, right, forward, pickup, drop, toggle, done.
N_ACTIONS = 7
# The 7x7 MiniGrid encoding (object, colour, state) plus the activation channel.
OBS_CHANNELS: tuple[str, ...] = ("object", "color", "state", "target")

KIX_CNN_DEFAULTS: dict[str, Any] = {
    "in_channels": len(OBS_CHANNELS),
    "view_size": VIEW_SIZE,
    "channels": [16, 32, 64],
    "hidden": 64,
    "n_actions": N_ACTIONS,
    "head_activation": "tanh",
}

Builder = Callable[[dict], Any]


class ArchitectureError(UserError, ValueError):
    """An unknown architecture or a config it cannot build."""


def _build_kix_cnn(config: dict) -> Any:
    from kix_registry.nets import KixCNNPolicy  # torch is imported only here

    return KixCNNPolicy(**config)


# Architectures kix_registry itself provides; plugins add theirs through the hook.
BUILTIN_ARCHITECTURES: dict[str, tuple[Builder, dict[str, Any]]] = {
    DEFAULT_ARCH: (_build_kix_cnn, KIX_CNN_DEFAULTS),
}


@dataclass(frozen=True)
class PolicySpec:
    """Which network acts for a skill: ``arch`` and its JSON-serialisable ``config``.

    For ``kix-cnn`` the config is completed with :data:`KIX_CNN_DEFAULTS`, and the
    completed config is what a weights file stores, so a file keeps rebuilding the same
    network even if the defaults change later.
    """

    arch: str = DEFAULT_ARCH
    config: Mapping[str, Any] = field(default_factory=dict)

    def resolved_config(self) -> dict[str, Any]:
        """The config with the architecture's defaults filled in, validated as JSON."""
        config = dict(self.config)
        if self.arch in BUILTIN_ARCHITECTURES:
            defaults = BUILTIN_ARCHITECTURES[self.arch][1]
            unknown = sorted(set(config) - set(defaults))
            if unknown:
                raise ArchitectureError(f"{self.arch}: unknown config keys {unknown}")
            config = {**defaults, **config}
        try:
            return json.loads(json.dumps(config))
        except (TypeError, ValueError) as error:
            raise ArchitectureError(f"{self.arch}: config is not JSON ({error})") from None

    def build(self, architectures: Mapping[str, Builder] | None = None) -> Any:
        """Build the torch module; ``architectures`` adds plugin-registered builders."""
        builders = {name: entry[0] for name, entry in BUILTIN_ARCHITECTURES.items()}
        builders.update(architectures or {})
        if self.arch not in builders:
            raise ArchitectureError(
                f"unknown architecture {self.arch!r} (known: {', '.join(sorted(builders))})"
            )
        try:
            return builders[self.arch](self.resolved_config())
        except ArchitectureError:
            raise
        except (TypeError, ValueError) as error:
            raise ArchitectureError(f"{self.arch}: cannot build from config ({error})") from None

    def obs_spec(self) -> dict[str, Any]:
        """What the network expects as input, stored with its weights."""
        config = self.resolved_config()
        size = int(config.get("view_size", VIEW_SIZE))
        return {
            "layout": "CHW",
            "shape": [int(config.get("in_channels", len(OBS_CHANNELS))), size, size],
            "channels": list(OBS_CHANNELS),
            "dtype": "float32",
            "source": "minigrid 7x7 egocentric encoding + target activation channel",
        }


def encode_observation(image: np.ndarray, object_ids: np.ndarray, target_id: int) -> np.ndarray:
    """The 4-channel CHW input: MiniGrid's (7, 7, 3) image plus a target indicator.

    ``object_ids`` is the (7, 7) identity map of ``ObjectViewWrapper``; the fourth
    channel is 1 where the target object is visible and 0 elsewhere.
    """
    target = (np.asarray(object_ids) == target_id) & (target_id != 0)
    stacked = np.concatenate([np.asarray(image), target[..., None]], axis=-1)
    return np.ascontiguousarray(stacked.transpose(2, 0, 1), dtype=np.float32)


def _stacked(rows: Sequence[np.ndarray] | np.ndarray) -> np.ndarray:
    """A batch of arrays as one array (a batch array as it is)."""
    return rows if isinstance(rows, np.ndarray) else np.stack([np.asarray(r) for r in rows])


def encode_observations(
    images: Sequence[np.ndarray] | np.ndarray,
    object_ids: Sequence[np.ndarray] | np.ndarray,
    target_ids: Sequence[int] | np.ndarray,
) -> np.ndarray:
    """(B, 4, 7, 7): :func:`encode_observation` of each (image, identities, target),
    stacked, in a few array operations for the batch instead of four per observation.
    ``images`` and ``object_ids`` may be lists of arrays or (B, ...) batch arrays."""
    stacked = _stacked(images)  # (B, H, W, C)
    batch, height, width, channels = stacked.shape
    # written once into the CHW result: no (B, H, W, C + 1) temporary to transpose
    out = np.empty((batch, channels + 1, height, width), dtype=np.float32)
    out[:, :channels] = stacked.transpose(0, 3, 1, 2)
    targets = np.asarray(target_ids, dtype=np.int64)[:, None, None]
    out[:, channels] = (_stacked(object_ids) == targets) & (targets != 0)
    return out
