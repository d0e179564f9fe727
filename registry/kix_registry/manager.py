"""Plugin discovery: the pluggy manager, the ``kix.skills`` entry points, the registry.

Discovery never lets one broken plugin take kix down. A plugin that fails to import
(``sys.exit()`` included), whose hook has a bad signature, that implements a hook that
does not exist (usually a misspelling), whose hook raises (``SystemExit`` included: only
Ctrl-C passes through), or that registers an object breaking the Skill contract is
recorded as a :class:`PluginProblem` (with its distribution) and skipped.
Two plugins registering the same skill name is an error naming both: kix never
renames or silently prefers one.

``KIX_PLUGINS=a,b`` limits which plugins load; each item matches an entry-point name
(``open``) or a distribution name (``kix-skills``), case-insensitively, with ``_`` and
``-`` treated alike. Unset or empty loads every plugin; an item that matches no
installed plugin is an error (:class:`UnknownPluginError`), not a silent empty set.

Hooks run through pluggy's own hook executor, one plugin's implementation at a time
(inside every hookwrapper), so wrappers and pluggy's tracing see every call while a
plugin that raises still only loses its own registrations.
"""

from __future__ import annotations

import importlib.metadata
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import pluggy

from kix_registry import hookspecs
from kix_registry.errors import UserError
from kix_registry.hookspecs import ENTRY_POINT_GROUP, PROJECT_NAME
from kix_registry.policy import BUILTIN_ARCHITECTURES, Builder
from kix_registry.skill import VARIANTS, Skill, SkillContractError, check_skill

PLUGINS_ENV = "KIX_PLUGINS"
REGISTRY_DISTRIBUTION = "kix-registry"


class PluginError(UserError):
    """A plugin configuration kix cannot resolve on its own."""


class DuplicateSkillError(PluginError):
    """Two plugins registered the same skill name."""


class DuplicateArchitectureError(PluginError):
    """Two plugins registered the same architecture name."""


class UnknownPluginError(PluginError):
    """``KIX_PLUGINS`` names a plugin that is not installed."""


class UnknownSkillError(UserError, KeyError):
    """No installed plugin provides this skill."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return str(self.args[0])


@dataclass(frozen=True)
class PluginProblem:
    """A plugin that was skipped, and why."""

    plugin: str
    distribution: str
    # import-error, bad-hook, unknown-hook, hook-error, invalid-skill, invalid-architecture
    kind: str
    message: str

    def __str__(self) -> str:
        return f"plugin {self.plugin!r} from {self.distribution} ({self.kind}): {self.message}"


@dataclass(frozen=True)
class SkillEntry:
    """A registered skill and who provides it."""

    skill: Skill
    distribution: str
    plugin: str


@dataclass(frozen=True)
class ArchitectureEntry:
    """A registered policy architecture and who provides it."""

    name: str
    builder: Builder
    distribution: str
    plugin: str


@dataclass
class SkillRegistry:
    """What discovery found: skills, architectures, loaded plugins and problems."""

    skills: dict[str, SkillEntry] = field(default_factory=dict)
    architectures: dict[str, ArchitectureEntry] = field(default_factory=dict)
    plugins: list[tuple[str, str]] = field(default_factory=list)  # (plugin, distribution)
    problems: list[PluginProblem] = field(default_factory=list)
    hooks: dict[str, list[str]] = field(default_factory=dict)  # plugin -> hooks it implements

    def __iter__(self) -> Iterator[SkillEntry]:
        return iter(self.ordered())

    def __len__(self) -> int:
        return len(self.skills)

    def __contains__(self, name: object) -> bool:
        return name in self.skills

    def ordered(self) -> list[SkillEntry]:
        """Entries sorted by ``(skill.order, name)``: a stable, install-order-free order."""
        return sorted(self.skills.values(), key=lambda e: (e.skill.order, e.skill.name))

    def get(self, name: str) -> SkillEntry:
        if name not in self.skills:
            known = ", ".join(e.skill.name for e in self.ordered()) or "none"
            raise UnknownSkillError(f"unknown skill {name!r} (installed: {known})")
        return self.skills[name]

    def interaction_names(self, variant: str = "kix-r") -> list[str]:
        """The interaction set of an agent variant, in action-index order."""
        if variant not in VARIANTS:
            raise ValueError(f"unknown agent variant {variant!r} (known: {', '.join(VARIANTS)})")
        return [e.skill.name for e in self.ordered() if variant in e.skill.variants]

    def builders(self) -> dict[str, Builder]:
        """Architecture name -> builder, for :meth:`PolicySpec.build` and weight loading."""
        return {name: entry.builder for name, entry in self.architectures.items()}


def make_plugin_manager() -> pluggy.PluginManager:
    """A fresh pluggy manager with kix's hookspecs and nothing registered."""
    pm = pluggy.PluginManager(PROJECT_NAME)
    pm.add_hookspecs(hookspecs)
    return pm


def _norm(name: str) -> str:
    return name.strip().lower().replace("_", "-")


def plugin_filter(value: str | None = None) -> set[str] | None:
    """The set of allowed plugin names from ``KIX_PLUGINS`` (None means all)."""
    value = os.environ.get(PLUGINS_ENV, "") if value is None else value
    names = {_norm(n) for n in value.split(",") if n.strip()}
    return names or None


def skill_entry_points() -> list[tuple[importlib.metadata.EntryPoint, str]]:
    """Every ``kix.skills`` entry point with its distribution name, sorted."""
    found: dict[tuple[str, str], tuple[importlib.metadata.EntryPoint, str]] = {}
    for dist in importlib.metadata.distributions():
        dist_name = dist.metadata["Name"] or "unknown"
        for ep in dist.entry_points:
            # A distribution seen twice on sys.path counts once: the first one wins,
            # as it does for imports.
            if ep.group == ENTRY_POINT_GROUP:
                found.setdefault((_norm(dist_name), ep.name), (ep, dist_name))
    return [found[key] for key in sorted(found)]


class _Discovery:
    def __init__(self, registry: SkillRegistry) -> None:
        self.registry = registry
        self.pm = make_plugin_manager()
        self.loaded: list[tuple[Any, str, str]] = []  # (plugin object, plugin name, dist)

    def problem(self, plugin: str, dist: str, kind: str, error: BaseException | str) -> None:
        message = error if isinstance(error, str) else _one_line(error)
        self.registry.problems.append(PluginProblem(plugin, dist, kind, message))

    def add(self, plugin: Any, name: str, dist: str) -> None:
        try:
            self.pm.register(plugin, name=name)
        except pluggy.PluginValidationError as error:
            self.problem(name, dist, "bad-hook", error)
            return
        except ValueError as error:  # pluggy: same plugin object or name twice
            self.problem(name, dist, "bad-hook", error)
            return
        try:
            self.pm.check_pending()
        except pluggy.PluginValidationError as error:
            self.pm.unregister(plugin)
            self.problem(name, dist, "unknown-hook", error)
            return
        self.loaded.append((plugin, name, dist))
        self.registry.plugins.append((name, dist))
        callers = self.pm.get_hookcallers(plugin) or []
        self.registry.hooks[name] = sorted(caller.name for caller in callers)

    def run_hooks(self) -> None:
        for plugin, name, dist in self.loaded:
            self._call(plugin, name, dist, "register_architectures", self._collect_architecture)
        for plugin, name, dist in self.loaded:
            self._call(plugin, name, dist, "register_skills", self._collect_skill)

    def _call(self, plugin: Any, name: str, dist: str, hook: str, collect: Callable) -> None:
        impls = getattr(self.pm.hook, hook).get_hookimpls()
        if not any(i.plugin is plugin and not _wraps(i) for i in impls):
            return
        # This plugin's implementation alone, inside every wrapper, run by pluggy's own
        # executor (what ``pm.hook.<name>(...)`` runs, so tracing and wrappers see it).
        # ``subset_hook_caller`` would do the same but needs hashable plugin objects.
        selected = [i for i in impls if i.plugin is plugin or _wraps(i)]
        pending: list[tuple] = []

        def register(*args: Any) -> None:
            pending.append(args)

        try:
            self.pm._hookexec(hook, selected, {"register": register}, False)
        except KeyboardInterrupt:
            raise
        except BaseException as error:  # a plugin's bug, even sys.exit(), must not end kix
            self.problem(name, dist, "hook-error", f"{hook} raised {_one_line(error)}")
            return
        # Commit only after the hook finished, so a half-run hook adds nothing.
        for args in pending:
            collect(name, dist, *args)

    def _collect_skill(self, plugin: str, dist: str, *args: Any) -> None:
        if len(args) != 1:
            self.problem(plugin, dist, "invalid-skill", f"register() takes one skill, got {args}")
            return
        skill = args[0]
        try:
            check_skill(skill)
        except SkillContractError as error:
            self.problem(plugin, dist, "invalid-skill", error)
            return
        except KeyboardInterrupt:
            raise
        except BaseException as error:  # a property of the plugin's skill that raises
            self.problem(plugin, dist, "invalid-skill", f"checking it raised {_one_line(error)}")
            return
        existing = self.registry.skills.get(skill.name)
        if existing is not None:
            raise DuplicateSkillError(
                f"skill {skill.name!r} is registered by both {existing.distribution} "
                f"(plugin {existing.plugin!r}) and {dist} (plugin {plugin!r}); uninstall one "
                f"or choose with {PLUGINS_ENV}"
            )
        self.registry.skills[skill.name] = SkillEntry(skill, dist, plugin)

    def _collect_architecture(self, plugin: str, dist: str, *args: Any) -> None:
        if len(args) != 2 or not isinstance(args[0], str) or not callable(args[1]):
            self.problem(plugin, dist, "invalid-architecture", "register() takes (name, builder)")
            return
        name, builder = args
        existing = self.registry.architectures.get(name)
        if existing is not None:
            raise DuplicateArchitectureError(
                f"architecture {name!r} is registered by both {existing.distribution} "
                f"(plugin {existing.plugin!r}) and {dist} (plugin {plugin!r})"
            )
        self.registry.architectures[name] = ArchitectureEntry(name, builder, dist, plugin)


def _wraps(impl: Any) -> bool:
    """A hookwrapper (old or new style) runs around the others; it registers nothing."""
    return bool(getattr(impl, "hookwrapper", False) or getattr(impl, "wrapper", False))


def _one_line(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0]}" if text else type(error).__name__


def discover(
    *,
    only: Iterable[str] | None = None,
    entry_points: bool = True,
    plugins: Sequence[tuple[Any, str, str]] = (),
) -> SkillRegistry:
    """Load plugins and collect what they register.

    ``only`` limits plugins like ``KIX_PLUGINS`` (which it defaults to). With
    ``entry_points=False`` only ``plugins`` are used: ``(object, name, distribution)``
    triples registered directly, as tests and embedding code do.

    Raises :class:`DuplicateSkillError` / :class:`DuplicateArchitectureError`;
    every other plugin problem is in ``registry.problems``.
    """
    allowed = plugin_filter() if only is None else ({_norm(n) for n in only} or None)
    registry = SkillRegistry()
    for arch, (builder, _defaults) in BUILTIN_ARCHITECTURES.items():
        registry.architectures[arch] = ArchitectureEntry(
            arch, builder, REGISTRY_DISTRIBUTION, "kix_registry"
        )
    found = _Discovery(registry)

    def wanted(name: str, dist: str) -> bool:
        return allowed is None or _norm(name) in allowed or _norm(dist) in allowed

    installed = skill_entry_points() if entry_points else []
    if allowed is not None:
        known = {_norm(n) for ep, dist in installed for n in (ep.name, dist)}
        known |= {_norm(n) for _, name, dist in plugins for n in (name, dist)}
        unknown = sorted(allowed - known)
        if unknown:
            have = ", ".join(sorted({ep.name for ep, _ in installed})) or "none"
            raise UnknownPluginError(
                f"{PLUGINS_ENV} names {', '.join(repr(n) for n in unknown)}, which no installed "
                f"plugin or distribution is called (installed plugins: {have}); fix or unset "
                f"{PLUGINS_ENV}"
            )
    if entry_points:
        for ep, dist in installed:
            if not wanted(ep.name, dist):
                continue
            try:
                plugin = ep.load()
            except KeyboardInterrupt:
                raise
            except BaseException as error:  # ImportError, SyntaxError, even sys.exit()
                found.problem(ep.name, dist, "import-error", error)
                continue
            found.add(plugin, ep.name, dist)
    for plugin, name, dist in plugins:
        if wanted(name, dist):
            found.add(plugin, name, dist)
    found.run_hooks()
    return registry


def interaction_names(variant: str = "kix-r", registry: SkillRegistry | None = None) -> list[str]:
    """The interaction set the meta-policy acts over, in action-index order."""
    return (registry or discover()).interaction_names(variant)
