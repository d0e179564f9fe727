"""kix_registry: the SDK that kix and every skill plugin are written against.

Importing it never imports torch; only building a network or loading weights does.
"""

from kix_registry.hookspecs import ENTRY_POINT_GROUP, hookimpl, hookspec
from kix_registry.policy import DEFAULT_ARCH, PolicySpec, encode_observation
from kix_registry.skill import VARIANTS, Skill, WeightsRef, weights_filename
from kix_registry.state import OBJECT_TYPES, InteractionState, ObjectInfo

__version__ = "0.1.0"

__all__ = [
    "DEFAULT_ARCH",
    "ENTRY_POINT_GROUP",
    "OBJECT_TYPES",
    "VARIANTS",
    "InteractionState",
    "ObjectInfo",
    "PolicySpec",
    "Skill",
    "WeightsRef",
    "encode_observation",
    "hookimpl",
    "hookspec",
    "weights_filename",
]
