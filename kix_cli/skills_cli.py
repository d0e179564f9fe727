"""``kix skills``: list, show, export and import interaction skills and their weights.

Skills come only from plugins (:mod:`kix_registry.manager`); this module never runs a
hook at import time and imports torch only inside the commands that verify weights.

A run checkpoint keeps its skill weights as ``<CKPT>/skills/<name>.<variant>.safetensors``
(:data:`CHECKPOINT_SKILLS_DIR`); ``export`` copies them out into a plain folder, which
``$KIX_SKILL_WEIGHTS`` or a plugin's ``weights/`` package data can serve, and ``import``
copies such files into a checkpoint (the transfer experiment swaps skills in this way).
Every copy is verified first and keeps its metadata.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from kix_registry.manager import SkillEntry, SkillRegistry

CHECKPOINT_SKILLS_DIR = "skills"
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


def _error(message: str, usage: bool = False) -> Exception:
    from kix_cli.cli import EXIT_USAGE, KixError  # lazy: cli.py imports this module

    return KixError(message, EXIT_USAGE if usage else 1)


def _stderr():
    from rich.console import Console

    return Console(stderr=True)


def _registry() -> SkillRegistry:
    from kix_registry.manager import PluginError, discover

    try:
        registry = discover()
    except PluginError as error:
        raise _error(str(error)) from None
    console = _stderr()
    for problem in registry.problems:
        console.print(f"[yellow]warning:[/] skipped {problem}", markup=True, highlight=False)
    return registry


def _check_variant(variant: str) -> None:
    from kix_registry import VARIANTS

    if variant not in VARIANTS:
        raise _error(f"--variant must be one of {', '.join(VARIANTS)}, got {variant!r}", True)


def _weights_summary(entry: SkillEntry, variant: str) -> dict[str, Any]:
    """``{"source", "trained_on", "frames"}`` (plus ``path``/``error`` when relevant)."""
    from kix_registry.weights import WeightsError, read_metadata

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


def _weights_text(summary: dict[str, Any]) -> str:
    if summary.get("error"):
        return f"{summary['source']} (unreadable)"
    if summary["source"] == "untrained":
        return "untrained"
    trained = summary["trained_on"] or "unknown"
    return f"{summary['source']}: {trained}, {summary['frames']:,} frames"


def _weight_files(source: Path) -> list[Path]:
    """Weights files of a checkpoint, a folder of weights, or one file."""
    if source.is_file():
        return [source]
    if not source.is_dir():
        raise _error(f"no such checkpoint or weights folder: {source}", True)
    folder = source / CHECKPOINT_SKILLS_DIR
    folder = folder if folder.is_dir() else source
    return sorted(folder.glob(f"*{WEIGHTS_SUFFIX}"))


def _copy_verified(
    files: list[Path], destination: Path, skills: list[str], variant: str | None
) -> list[dict[str, Any]]:
    """Verify each file fully, then write it to ``destination`` with its metadata."""
    from kix_registry.skill import weights_filename
    from kix_registry.weights import WeightsError, load_weights, read_metadata, resave

    if not files:
        raise _error("no skill weights files found", True)
    chosen = []
    for path in files:
        try:
            metadata = read_metadata(path)
        except WeightsError as error:
            raise _error(str(error)) from None
        if skills and metadata.skill not in skills:
            continue
        if variant and metadata.variant != variant:
            continue
        chosen.append((path, metadata))
    missing = sorted(set(skills) - {m.skill for _, m in chosen})
    if missing:
        raise _error(f"no weights for skill {missing[0]!r} in {files[0].parent}", True)
    if not chosen:
        raise _error("no skill weights to copy", True)

    builders = _registry().builders()
    written = []
    for path, metadata in chosen:
        target = destination / weights_filename(metadata.skill, metadata.variant)
        try:
            # Full check (checksum, shapes) before anything is written.
            load_weights(path, skill=metadata.skill, architectures=builders)
            resave(path, target)
        except WeightsError as error:
            raise _error(str(error)) from None
        written.append(
            {
                "skill": metadata.skill,
                "variant": metadata.variant,
                "from": str(path),
                "to": str(target),
                "sha256": metadata.sha256,
            }
        )
    return written


def _report_copies(written: list[dict[str, Any]], as_json: bool) -> None:
    if as_json:
        print(json.dumps(written, indent=2))
        return
    console = _stderr()
    for item in written:
        console.print(f"{item['skill']} ({item['variant']}) -> {item['to']}", highlight=False)


def build_skills_app() -> typer.Typer:
    """The ``kix skills`` sub-app."""
    app = typer.Typer(
        name="skills",
        help="List, show, export and import interaction skills and their weights.",
        no_args_is_help=True,
        add_completion=False,
        pretty_exceptions_enable=False,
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
            texts.append(_weights_text(summary))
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
        Console().print(table)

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
            raise _error(str(error), True) from None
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
        ckpt: Annotated[Path, typer.Argument(help="Run checkpoint folder (or a weights file).")],
        out: Annotated[Path, typer.Option("--out", help="Folder to write weights files into.")],
        skill: SkillOption = None,
        variant: VariantFilter = None,
        as_json: JsonOption = False,
    ) -> None:
        """Copy skill weights out of a checkpoint into a folder, verified, metadata kept.

        Point $KIX_SKILL_WEIGHTS at the folder, or ship its files in a plugin's
        weights/ package data.
        """
        if variant:
            _check_variant(variant)
        written = _copy_verified(_weight_files(ckpt), out, skill or [], variant)
        _report_copies(written, as_json)

    @app.command("import")
    def import_weights(
        source: Annotated[Path, typer.Argument(help="Weights file or folder of weights files.")],
        into: Annotated[Path, typer.Option("--into", help="Run checkpoint folder to update.")],
        skill: SkillOption = None,
        variant: VariantFilter = None,
        as_json: JsonOption = False,
    ) -> None:
        """Copy skill weights into a checkpoint's skills/ folder (swap skills in)."""
        if variant:
            _check_variant(variant)
        if not into.is_dir():
            raise _error(f"no such checkpoint folder: {into}", True)
        files = _weight_files(source)
        written = _copy_verified(files, into / CHECKPOINT_SKILLS_DIR, skill or [], variant)
        _report_copies(written, as_json)

    return app
