"""``kix skills``: list, show, export and import interaction skills and their weights.

Skills come only from plugins (:mod:`kix_registry.manager`); this module never runs a
hook at import time and imports torch only inside the commands that verify weights.

A run checkpoint is one safetensors file (:mod:`kix_cli.checkpoint`) holding every
skill's weights under ``skill/<name>/``. ``export`` writes them out as standalone
``<name>.<variant>.safetensors`` files into a folder, which ``$KIX_SKILL_WEIGHTS`` or a
plugin's ``weights/`` package data can serve; ``import`` swaps such files into a
checkpoint, rewriting it atomically (the transfer experiment swaps skills in this way).
Everything is verified (checksums, shapes) before anything is written, and the skill
metadata is kept both ways.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from kix_cli.cli.display import stderr
from kix_cli.cli.errors import fail, fail_from
from kix_cli.cli.options import command_group

if TYPE_CHECKING:
    from kix_registry.manager import SkillEntry, SkillRegistry

WEIGHTS_SUFFIX = ".safetensors"

# Option types live at module level: typer resolves the (string) annotations here.
VariantOption = Annotated[
    str, typer.Option("--variant", help="Agent variant whose weights to report: kix-a or kix-r.")
]

SkillOption = Annotated[
    list[str] | None, typer.Option("--skill", help="Only this skill (repeatable).")
]
VariantFilter = Annotated[
    str | None, typer.Option("--variant", help="Only weights of this agent variant.")
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print what was written as JSON.")]


def _registry() -> SkillRegistry:
    from kix_registry.manager import PluginError, discover

    try:
        registry = discover()
    except PluginError as error:
        raise fail(str(error)) from None
    console = stderr()
    for problem in registry.problems:
        console.print(
            f"[yellow]warning:[/] skipped {problem}", markup=True, highlight=False, soft_wrap=True
        )
    return registry


def _plugin_rows(registry: SkillRegistry) -> list[dict[str, Any]]:
    """One row per loaded plugin: name, distribution, its version, hooks, registrations."""
    from importlib.metadata import PackageNotFoundError, version

    rows = []
    for name, dist in registry.plugins:
        try:
            dist_version: str | None = version(dist)
        except PackageNotFoundError:  # a plugin registered directly, not installed
            dist_version = None
        rows.append(
            {
                "name": name,
                "distribution": dist,
                "version": dist_version,
                "hooks": registry.hooks.get(name, []),
                "skills": [e.skill.name for e in registry if e.plugin == name],
                "architectures": [
                    a.name for a in registry.architectures.values() if a.plugin == name
                ],
            }
        )
    return rows


def _check_variant(variant: str) -> None:
    from kix_registry import VARIANTS

    if variant not in VARIANTS:
        raise fail(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}", True)


def _weights_summary(entry: SkillEntry, variant: str) -> dict[str, Any]:
    """``{"source", "trained_on", "frames"}`` (plus ``path``/``error`` when relevant)."""
    from kix_registry.weights import WeightsError, read_metadata

    if variant not in entry.skill.variants:  # KIX-A has no reach skill
        return {"source": "not-in-variant", "trained_on": None, "frames": None}
    ref = entry.skill.weights(variant)
    summary: dict[str, Any] = {"source": ref.source, "trained_on": None, "frames": None}
    if ref.path is None:
        return summary
    summary["path"] = str(ref.path)
    try:
        metadata = read_metadata(ref.path, skill=entry.skill.name)
    except WeightsError as error:
        summary["error"] = str(error)
        return summary
    summary["trained_on"] = metadata.trained_on or None
    summary["frames"] = metadata.frames
    return summary


def _weights_text(summary: dict[str, Any], variant: str) -> str:
    if summary["source"] == "not-in-variant":
        return f"not a {variant} skill"
    if summary.get("error"):
        return f"{summary['source']} (unreadable)"
    if summary["source"] == "untrained":
        return "untrained"
    trained = summary["trained_on"] or "unknown"
    return f"{summary['source']}: {trained}, {summary['frames']:,} frames"


def _weight_files(source: Path) -> list[Path]:
    """One weights file, or the weights files of a folder."""
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise fail(f"no such weights file or folder: {source}", True)
    files = sorted(source.glob(f"*{WEIGHTS_SUFFIX}"))
    if not files:
        raise fail(f"no *{WEIGHTS_SUFFIX} skill weights files in {source}", True)
    return files


def _checkpoint_error(error: Exception) -> Exception:
    return fail_from(error)


def _select(
    found: dict[str, str], skills: list[str], variant: str | None, where: Path
) -> list[str]:
    """Names in ``found`` (skill -> variant) that pass ``--skill`` and ``--variant``."""
    missing = sorted(set(skills) - set(found))
    if missing:
        have = ", ".join(sorted(found)) or "none"
        raise fail(f"no weights for skill {missing[0]!r} in {where} (it has: {have})", True)
    chosen = [
        name
        for name in sorted(found)
        if (not skills or name in skills) and (not variant or found[name] == variant)
    ]
    if not chosen:
        raise fail(f"no skill weights to copy from {where} with these filters", True)
    return chosen


def _export(
    ckpt_path: Path, out: Path, skills: list[str], variant: str | None
) -> list[dict[str, Any]]:
    """Write the chosen skills of a checkpoint as standalone weights files in ``out``."""
    from kix_registry.weights import WeightsError, read_metadata

    from kix_cli.checkpoint import (
        CheckpointError,
        load_checkpoint,
        skill_weights_file_from_checkpoint,
    )

    try:
        ckpt = load_checkpoint(ckpt_path, map_optimizers=False)  # checksums verified here
    except CheckpointError as error:
        raise _checkpoint_error(error) from None
    found = {name: ckpt.skills[name]["variant"] for name in ckpt.skill_names()}
    chosen = _select(found, skills, variant, ckpt_path)
    builders = _registry().builders()
    from kix_registry.skill import weights_filename

    from kix_cli.cli.guards import check_folder
    from kix_cli.staging import missing_folders, remove_folders, replace_all, staging_folder

    targets = {name: out / weights_filename(name, found[name]) for name in chosen}
    for target in targets.values():
        if target.is_dir() or (target.exists() and not target.is_file()):
            raise fail(
                f"--out {out}: {target.name} is in the way (not a file); move it or "
                "choose another folder",
                usage=True,
            )
    created = missing_folders(out)  # removed again if the export fails
    check_folder(out, "--out")
    # All or nothing: every file is written and verified in a staging folder inside
    # ``out`` first; only then are they moved into place, and if one move fails the
    # files already moved get their old contents back, so ``out`` is as it was.
    written = []
    published = False
    try:
        with staging_folder(out, ".kix-export-") as staging:
            for name in chosen:
                try:
                    staged = skill_weights_file_from_checkpoint(
                        ckpt, name, staging, architectures=builders
                    )
                    metadata = read_metadata(staged, skill=name)
                except (CheckpointError, WeightsError) as error:
                    raise fail(f"checkpoint {ckpt_path}: {error}; nothing was written") from None
                written.append(
                    {
                        "skill": name,
                        "variant": metadata.variant,
                        "from": str(ckpt_path),
                        "to": str(targets[name]),
                        "sha256": metadata.sha256,
                        "staged": staged,
                    }
                )
            replace_all([(e.pop("staged"), Path(e["to"])) for e in written], staging / "old")
            published = True
    except OSError as error:
        name = getattr(error, "filename2", None) or getattr(error, "filename", None)
        where = f" {Path(name).name}" if name else ""
        raise fail(
            f"--out {out}: cannot write{where} ({error.strerror or error}); nothing was "
            "written, choose another folder"
        ) from None
    finally:
        if not published:
            remove_folders(created)
    return written


def _import(
    files: list[Path], into: Path, skills: list[str], variant: str | None
) -> list[dict[str, Any]]:
    """:func:`_import_locked` holding the checkpoint's lock, so a run writing it meanwhile
    (whose next save would undo the import) is refused instead."""
    from kix_cli.runlock import OutputLockedError, output_lock

    try:
        with output_lock(into, "kix skills import"):
            return _import_locked(files, into, skills, variant)
    except OutputLockedError as error:
        raise fail(str(error)) from None
    except OSError as error:  # no lock file beside a checkpoint in a read-only folder
        raise fail(f"cannot write checkpoint {into}: {error.strerror or error}") from None


def _import_locked(
    files: list[Path], into: Path, skills: list[str], variant: str | None
) -> list[dict[str, Any]]:
    """Verify each weights file fully, swap it into the checkpoint, write that once."""
    from kix_registry.weights import WeightsError, load_weights, read_metadata

    from kix_cli.checkpoint import (
        CheckpointError,
        checkpoint_with_skill,
        load_checkpoint,
        save_checkpoint,
    )

    by_skill: dict[str, tuple[Path, str]] = {}
    for path in files:
        try:
            metadata = read_metadata(path)
        except WeightsError as error:
            if _is_checkpoint(path):
                raise fail(
                    f"{path} is a run checkpoint, not a skill weights file; "
                    "write its skills out with `kix skills export` first",
                    True,
                ) from None
            raise fail(str(error)) from None
        if variant and metadata.variant != variant:
            continue
        if metadata.skill in by_skill:
            raise fail(
                f"both {by_skill[metadata.skill][0]} and {path} hold skill "
                f"{metadata.skill!r}; pass --variant or --skill",
                True,
            )
        by_skill[metadata.skill] = (path, metadata.variant)
    where = files[0] if len(files) == 1 else files[0].parent
    chosen = _select({k: v for k, (_, v) in by_skill.items()}, skills, None, where)

    try:
        ckpt = load_checkpoint(into)
    except CheckpointError as error:
        raise _checkpoint_error(error) from None
    builders = _registry().builders()
    written = []
    for name in chosen:
        path = by_skill[name][0]
        try:
            # Full check (checksum, shapes) before anything is written.
            loaded = load_weights(path, skill=name, architectures=builders)
            ckpt = checkpoint_with_skill(ckpt, name, loaded.module.state_dict(), loaded.metadata)
        except (WeightsError, CheckpointError) as error:
            raise fail(f"cannot import {path} into {into}: {error}") from None
        written.append(
            {
                "skill": name,
                "variant": loaded.metadata.variant,
                "from": str(path),
                "to": str(into),
                "sha256": loaded.metadata.sha256,
            }
        )
    try:
        save_checkpoint(into, ckpt)  # atomic: the old file stays intact if this fails
    except (CheckpointError, OSError) as error:
        raise fail(f"cannot write checkpoint {into}: {error}") from None
    return written


def _is_checkpoint(path: Path) -> bool:
    from kix_cli.checkpoint import CheckpointError, read_checkpoint_info

    try:
        read_checkpoint_info(path)
    except CheckpointError:
        return False
    return True


def _report_copies(written: list[dict[str, Any]], as_json: bool) -> None:
    if as_json:
        print(json.dumps(written, indent=2))
        return
    console = stderr()
    for item in written:
        console.print(f"{item['skill']} ({item['variant']}) -> {item['to']}", highlight=False)


def build_skills_app() -> typer.Typer:
    """The ``kix skills`` sub-app."""
    app = command_group(
        "skills", "List, show, export and import interaction skills and their weights."
    )

    @app.command("list")
    def list_skills(
        as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
        variant: VariantOption = "kix-r",
    ) -> None:
        """List installed skills: version, distribution, object types, weights."""
        _check_variant(variant)
        registry = _registry()
        rows, texts = [], []
        for entry in registry:
            summary = _weights_summary(entry, variant)
            texts.append(_weights_text(summary, variant))
            rows.append(
                {
                    "name": entry.skill.name,
                    "version": entry.skill.version,
                    "distribution": entry.distribution,
                    "applies_to": list(entry.skill.applies_to),
                    "weights": {k: summary[k] for k in ("source", "trained_on", "frames")},
                }
            )
        if as_json:
            print(json.dumps(rows, indent=2))
            return
        from rich.console import Console
        from rich.table import Table

        table = Table(title=f"kix skills ({variant} weights)")
        for column in ("name", "version", "distribution", "applies to", "weights"):
            table.add_column(column)
        for row, text in zip(rows, texts):
            table.add_row(
                row["name"], row["version"], row["distribution"], ", ".join(row["applies_to"]), text
            )
        console = Console()
        console.print(table)
        plugins = Table(title="plugins")
        for column in ("plugin", "distribution", "version", "hooks", "registers"):
            plugins.add_column(column)
        for row in _plugin_rows(registry):
            registers = [*row["skills"], *(f"arch {a}" for a in row["architectures"])]
            plugins.add_row(
                row["name"],
                row["distribution"],
                row["version"] or "?",
                ", ".join(row["hooks"]),
                ", ".join(registers),
            )
        console.print(plugins)
        architectures = Table(title="policy architectures")
        for column in ("name", "distribution", "plugin"):
            architectures.add_column(column)
        for entry in registry.architectures.values():
            architectures.add_row(entry.name, entry.distribution, entry.plugin)
        console.print(architectures)

    @app.command("plugins")
    def list_plugins() -> None:
        """Installed plugins as JSON: hooks, version, what each registers (as ``llm plugins``)."""
        print(json.dumps(_plugin_rows(_registry()), indent=2))

    @app.command()
    def show(
        name: Annotated[str, typer.Argument(help="Skill name, e.g. open-with-key.")],
        as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    ) -> None:
        """Show a skill's contract and the metadata of its weights."""
        from kix_registry.manager import UnknownSkillError
        from kix_registry.weights import WeightsError, read_metadata

        registry = _registry()
        try:
            entry = registry.get(name)
        except UnknownSkillError as error:
            raise fail(str(error), True) from None
        skill = entry.skill
        weights = {}
        for variant in skill.variants:
            ref = skill.weights(variant)
            info: dict[str, Any] = {"source": ref.source, "path": ref.path and str(ref.path)}
            if ref.path is not None:
                try:
                    metadata = read_metadata(ref.path, skill=skill.name)
                    info["metadata"] = metadata.to_strings()
                except WeightsError as error:
                    info["error"] = str(error)
            weights[variant] = info
        details = {
            "name": skill.name,
            "version": skill.version,
            "description": skill.description,
            "distribution": entry.distribution,
            "plugin": entry.plugin,
            "applies_to": list(skill.applies_to),
            "variants": list(skill.variants),
            "step_budget": {v: skill.budget(v) for v in skill.variants},
            "policy": {"arch": skill.policy.arch, "config": skill.policy.resolved_config()},
            "weights": weights,
        }
        if as_json:
            print(json.dumps(details, indent=2))
            return
        from rich.console import Console

        console = Console()
        console.print(f"[bold]{skill.name}[/] {skill.version}  ({entry.distribution})")
        console.print(skill.description, highlight=False)
        console.print(f"applies to: {', '.join(skill.applies_to)}")
        budgets = ", ".join(f"{v}: {n}" for v, n in details["step_budget"].items())
        console.print(f"variants and step budgets: {budgets}")
        console.print(f"policy: {skill.policy.arch} {json.dumps(details['policy']['config'])}")
        for variant, info in weights.items():
            line = f"weights ({variant}): {info['source']}"
            if info["path"]:
                line += f"  {info['path']}"
            console.print(line, highlight=False)
            if "error" in info:
                console.print(f"  [red]{info['error']}[/]", highlight=False)
            for key, value in info.get("metadata", {}).items():
                console.print(f"  {key} = {value}", highlight=False, markup=False)

    @app.command()
    def export(
        ckpt: Annotated[Path, typer.Argument(help="Run checkpoint file (.ckpt).")],
        out: Annotated[Path, typer.Option("--out", help="Folder to write weights files into.")],
        skill: SkillOption = None,
        variant: VariantFilter = None,
        as_json: JsonOption = False,
    ) -> None:
        """Write a checkpoint's skills out as <name>.<variant>.safetensors, verified.

        Metadata is kept. Point $KIX_SKILL_WEIGHTS at the folder, or ship its files in
        a plugin's weights/ package data.
        """
        if variant:
            _check_variant(variant)
        _report_copies(_export(ckpt, out, skill or [], variant), as_json)

    @app.command("import")
    def import_weights(
        source: Annotated[Path, typer.Argument(help="Weights file or folder of weights files.")],
        into: Annotated[
            Path, typer.Option("--into", help="Run checkpoint file (.ckpt) to update.")
        ],
        skill: SkillOption = None,
        variant: VariantFilter = None,
        as_json: JsonOption = False,
    ) -> None:
        """Swap skill weights into a checkpoint, verified; the file is rewritten atomically.

        Only skills the checkpoint already has, with the same variant, architecture,
        config and tensor shapes, are accepted.
        """
        if variant:
            _check_variant(variant)
        _report_copies(_import(_weight_files(source), into, skill or [], variant), as_json)

    return app
