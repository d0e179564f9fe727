"""The dependency direction docs/architecture.md states, checked on the source.

Every ``import`` and ``from ... import`` in ``kix_cli`` (at module level, inside
functions and under ``TYPE_CHECKING`` alike) is read with ``ast``, without importing
anything, and mapped to the layer of the module it names. A module may import its
own layer and the layers below it, never one above: the check fails with every
offending import listed, file and line.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "kix_cli"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

# What each layer may import (its own layer included), as docs/architecture.md says:
# cli/ -> the library modules -> learning -> execution -> interaction -> knowledge,
# with envs -> knowledge beside them. kix_registry and third-party packages are
# outside kix_cli and not checked here.
BELOW_LIBRARY = {"learning", "execution", "interaction", "knowledge", "envs"}
ALLOWED: dict[str, set[str]] = {
    "cli": {"cli", "library"} | BELOW_LIBRARY,
    "library": {"library"} | BELOW_LIBRARY,
    "learning": {"learning", "execution", "interaction", "knowledge"},
    "execution": {"execution", "interaction", "knowledge"},
    "interaction": {"interaction", "knowledge"},
    "envs": {"envs", "knowledge"},
    "knowledge": {"knowledge"},
}
# The command-line layer: the typer app, `python -m kix_cli`, and the package's own
# __init__ (it registers the gymnasium IDs, as `import kix_cli` promises).
CLI_MODULES = {"kix_cli", "kix_cli.__main__"}
# The modules of cli/ every command shares; the others are one command each.
CLI_SHARED = {"kix_cli.cli", "kix_cli.cli.options", "kix_cli.cli.display"}
CLI_SHARED |= {"kix_cli.cli.errors", "kix_cli.cli.guards"}


class Import(NamedTuple):
    module: str  # the importing module
    target: str  # the kix_cli module it names
    where: str  # path:line


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def layer(module: str) -> str:
    """The layer of a ``kix_cli`` module: its subpackage for the five lower ones,
    ``cli`` for the command line, ``library`` for every other module (``agent``,
    ``training``, ``evaluate``, ``render``, ``bench``, ``checkpoint``, ...)."""
    if module in CLI_MODULES:
        return "cli"
    sub = module.split(".")[1]
    if sub in {"cli", *BELOW_LIBRARY}:
        return sub
    return "library"


def kix_imports(path: Path, known: set[str], source: str | None = None) -> list[Import]:
    """Every import of a ``kix_cli`` module in one file (``source``, if given, read as
    that file's text), relative ones resolved.

    ``from kix_cli.x import y`` names ``kix_cli.x.y`` when that is a module of its
    own (``from kix_cli import api``), else ``kix_cli.x``."""
    module = module_name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    tree = ast.parse(path.read_text() if source is None else source, filename=str(path))
    found: list[Import] = []
    for node in ast.walk(tree):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                anchor = parts[: len(parts) - node.level + 1]
                base = ".".join([*anchor, *([base] if base else [])])
            for alias in node.names:
                candidate = f"{base}.{alias.name}"
                names.append(candidate if candidate in known else base)
        where = f"{path.relative_to(ROOT)}:{getattr(node, 'lineno', 0)}"
        found += [
            Import(module, name, where)
            for name in names
            if name == "kix_cli" or name.startswith("kix_cli.")
        ]
    return found


def all_imports() -> list[Import]:
    files = sorted(PACKAGE.rglob("*.py"))
    known = {module_name(path) for path in files}
    return [found for path in files for found in kix_imports(path, known)]


def upward(imports: list[Import]) -> list[str]:
    return [
        f"{i.where}: {i.module} ({layer(i.module)}) imports {i.target} ({layer(i.target)})"
        for i in imports
        if layer(i.target) not in ALLOWED[layer(i.module)]
    ]


def test_no_module_imports_a_higher_layer() -> None:
    bad = upward(all_imports())
    assert not bad, (
        "imports against the dependency direction of docs/architecture.md "
        "(move what is shared down to the lower layer):\n  " + "\n  ".join(bad)
    )


def test_command_modules_never_import_each_other() -> None:
    def command(module: str) -> bool:
        return module.startswith("kix_cli.cli.") and module not in CLI_SHARED

    bad = [
        f"{i.where}: {i.module} imports {i.target}"
        for i in all_imports()
        if command(i.module) and command(i.target) and i.target != i.module
    ]
    assert not bad, (
        "one command module imports another (what they share belongs in cli/options.py, "
        "display.py, errors.py or guards.py):\n  " + "\n  ".join(bad)
    )


def test_the_layers_are_the_ones_the_architecture_page_states() -> None:
    # If the page's sentence changes, ALLOWED above has to be read against it again.
    text = " ".join(ARCHITECTURE.read_text().split())
    stated = re.search(r"Dependencies run one way: (.+?) Imports inside functions", text)
    assert stated, "docs/architecture.md no longer states the dependency direction"
    chain = re.findall(r"`([a-z_/]+)`", stated.group(1))
    assert chain == [
        "cli/", "agent", "training", "evaluate", "render", "bench", "learning",
        "execution", "interaction", "knowledge", "envs", "knowledge", "kix_registry",
    ], stated.group(1)  # fmt: skip
    every_module = {layer(module_name(path)) for path in PACKAGE.rglob("*.py")}
    assert every_module == set(ALLOWED)


def test_the_check_sees_the_imports_and_would_report_an_upward_one() -> None:
    imports = all_imports()
    # Known edges (module level, inside a function, a bare `import kix_cli`), so that
    # a parser that finds nothing cannot pass.
    edges = {(i.module, i.target) for i in imports}
    assert ("kix_cli.execution.runner", "kix_cli.interaction.recommender") in edges
    assert ("kix_cli.learning.kix", "kix_cli.execution.runner") in edges
    assert ("kix_cli.envs.catalog", "kix_cli.knowledge") in edges  # inside a function
    assert ("kix_cli.cli", "kix_cli") in edges
    assert ("kix_cli.api", "kix_cli.training.start") in edges

    # An import of learning/ from execution/, inside a function, absolute and relative.
    runner = PACKAGE / "execution" / "runner.py"
    known = {module_name(path) for path in PACKAGE.rglob("*.py")}
    source = (
        "def f():\n"
        "    from kix_cli.learning.choices import AGENTS\n"
        "    from ..learning import choices\n"
        "    from . import exploration\n"
    )
    planted = kix_imports(runner, known, source)
    assert [i.target for i in planted] == [
        "kix_cli.learning.choices",
        "kix_cli.learning.choices",
        "kix_cli.execution.exploration",
    ]
    assert upward(planted) == [
        "kix_cli/execution/runner.py:2: kix_cli.execution.runner (execution) imports "
        "kix_cli.learning.choices (learning)",
        "kix_cli/execution/runner.py:3: kix_cli.execution.runner (execution) imports "
        "kix_cli.learning.choices (learning)",
    ]
