"""Install a plugin distribution into a temporary folder without pip.

``importlib.metadata`` finds any ``<name>-<version>.dist-info`` folder on ``sys.path``
with a ``METADATA`` and an ``entry_points.txt``; that is all kix's discovery reads, so
writing those two files plus the plugin's modules is an honest installation.
"""

from __future__ import annotations

import importlib
import sys
import textwrap
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

from kix_registry.hookspecs import ENTRY_POINT_GROUP


def write_dist(
    root: Path,
    dist: str,
    entry_points: Mapping[str, str],
    files: Mapping[str, str] = {},  # noqa: B006 - read only
    version: str = "0.1.0",
) -> Path:
    """Write ``files`` (relative path -> source) and ``dist``'s dist-info under ``root``."""
    for rel, source in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(source))
    info = root / f"{dist.replace('-', '_')}-{version}.dist-info"
    info.mkdir(parents=True, exist_ok=True)
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {dist}\nVersion: {version}\n")
    lines = [f"[{ENTRY_POINT_GROUP}]"] + [f"{k} = {v}" for k, v in entry_points.items()]
    (info / "entry_points.txt").write_text("\n".join(lines) + "\n")
    return info


@contextmanager
def on_sys_path(root: Path) -> Iterator[Path]:
    """Prepend ``root`` to ``sys.path``; afterwards remove it and forget its modules."""
    before = set(sys.modules)
    sys.path.insert(0, str(root))
    importlib.invalidate_caches()
    try:
        yield root
    finally:
        sys.path.remove(str(root))
        for name in set(sys.modules) - before:
            module = sys.modules.get(name)
            origin = getattr(module, "__file__", None) or ""
            if origin.startswith(str(root)):
                del sys.modules[name]
        importlib.invalidate_caches()


def write_builtin_duplicate(root: Path) -> Path:
    """``kix-skill-myopen``: a plugin registering the built-in ``Open`` skill again."""
    return write_dist(
        root,
        "kix-skill-myopen",
        {"myopen": "kix_myopen_plugin"},
        {
            "kix_myopen_plugin.py": """
            from kix_registry import hookimpl
            from kix_skills.open import Open

            @hookimpl
            def register_skills(register):
                register(Open())
            """
        },
    )
