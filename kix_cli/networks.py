"""Networks from their specs: the one way kix builds its torch modules.

A spec is what a checkpoint stores for each of its modules (``module_specs``):
``{"arch": ..., "config": ...}``, keyed ``meta``, ``skill/<name>`` or ``base``.
Training builds its networks from the specs it writes, and evaluation, acting, the
Ray actors and the API rebuild them from the specs they read, through
:func:`build_modules`, so a network is the same whoever builds it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch
    from kix_registry.manager import SkillRegistry

META = "meta"
"""The meta-policy's key; every other key is a policy of the plugin SDK
(:class:`~kix_registry.policy.PolicySpec`)."""


def build_modules(
    specs: Mapping[str, Mapping[str, Any]], registry: SkillRegistry | None = None
) -> dict[str, torch.nn.Module]:
    """One freshly initialised module per spec, built in the order of ``specs``
    (under a seed, the order decides each network's initial weights). ``registry``
    adds the architectures its plugins register to the built-in ones."""
    from kix_registry.policy import PolicySpec

    builders = registry.builders() if registry is not None else None
    modules: dict[str, torch.nn.Module] = {}
    for key, spec in specs.items():
        if key == META:
            from kix_cli.knowledge.metapolicy import MetaPolicy, MetaPolicyConfig

            modules[key] = MetaPolicy(MetaPolicyConfig(**spec["config"]))
        else:
            modules[key] = PolicySpec(spec["arch"], spec["config"]).build(builders)
    return modules
