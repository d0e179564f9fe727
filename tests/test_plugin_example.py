"""The third-party example plugin, installed onto a temporary sys.path with its dist-info.

This is what ``pip install examples/kix-skill-unblock`` leaves behind for discovery:
the package and a ``kix_skill_unblock-0.1.0.dist-info`` with ``METADATA`` and
``entry_points.txt``. The entry points are read from the example's own
``pyproject.toml``, so the test installs exactly what the package declares.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from kix_registry.hookspecs import ENTRY_POINT_GROUP
from kix_registry.manager import discover, interaction_names
from typer.testing import CliRunner

from kix_cli.cli.skills import build_skills_app

from .plugins.fakedist import on_sys_path, write_dist

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "kix-skill-unblock"
BUILTINS = ["reach", "open", "open-with-key", "reveal", "pickup", "drop"]


def example_project() -> dict:
    """The example's ``[project]`` table (tomllib is 3.11+; 3.10 gets a narrow parse)."""
    text = (EXAMPLE / "pyproject.toml").read_text()
    try:
        import tomllib
    except ImportError:
        import re

        fields = dict(re.findall(r'^(name|version) = "([^"]+)"', text, re.M))
        section = text.split(f'[project.entry-points."{ENTRY_POINT_GROUP}"]')[1].split("[")[0]
        points = dict(re.findall(r'^([\w-]+) = "([^"]+)"', section, re.M))
        return {**fields, "entry-points": {ENTRY_POINT_GROUP: points}}
    return tomllib.loads(text)["project"]


def install_example(root: Path) -> Path:
    project = example_project()
    shutil.copytree(EXAMPLE / "kix_skill_unblock", root / "kix_skill_unblock")
    write_dist(
        root,
        project["name"],
        project["entry-points"][ENTRY_POINT_GROUP],
        version=project["version"],
    )
    return root


@pytest.fixture(autouse=True)
def builtins_only(monkeypatch):
    # Whatever else is installed on this machine, count only the built-ins (and the
    # example where a test installs it: KIX_PLUGINS may name only installed plugins).
    monkeypatch.setenv("KIX_PLUGINS", "kix-skills")


def list_json() -> list[dict]:
    result = CliRunner().invoke(build_skills_app(), ["list", "--json"])
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout)


def test_installing_the_example_adds_a_seventh_skill_and_removing_it_restores_six(
    tmp_path, monkeypatch
):
    assert [row["name"] for row in list_json()] == BUILTINS
    assert interaction_names("kix-r") == BUILTINS

    with on_sys_path(install_example(tmp_path)):
        monkeypatch.setenv("KIX_PLUGINS", "kix-skills,kix-skill-unblock")
        rows = list_json()
        assert [row["name"] for row in rows] == [*BUILTINS, "unblock"]
        assert rows[-1] == {
            "name": "unblock",
            "version": "0.1.0",
            "distribution": "kix-skill-unblock",
            "applies_to": ["ball"],
            "weights": {"source": "untrained", "trained_on": None, "frames": None},
        }
        # The meta-policy's interaction set grows, appended after the built-ins.
        assert interaction_names("kix-r") == [*BUILTINS, "unblock"]
        assert interaction_names("kix-a") == [*BUILTINS[1:], "unblock"]
        assert discover().problems == []
        monkeypatch.setenv("KIX_PLUGINS", "kix-skills")

    assert [row["name"] for row in list_json()] == BUILTINS
    assert interaction_names("kix-r") == BUILTINS
    assert "kix_skill_unblock" not in sys.modules


def test_the_example_passes_its_own_tests(tmp_path):
    install_example(tmp_path)
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]),
    }
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(EXAMPLE / "tests")],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_example_imports_nothing_from_kix_itself():
    source = (EXAMPLE / "kix_skill_unblock" / "__init__.py").read_text()
    imports = {
        line.split()[1] for line in source.splitlines() if line.startswith(("from ", "import "))
    }
    assert imports <= {"__future__", "collections.abc", "typing", "kix_registry"}


def test_cli_warns_about_a_broken_plugin_and_lists_the_rest(tmp_path, monkeypatch):
    monkeypatch.setenv("KIX_PLUGINS", "kix-skills,kix-skill-broken")
    write_dist(
        tmp_path,
        "kix-skill-broken",
        {"broken": "kix_broken_cli_plugin"},
        {"kix_broken_cli_plugin.py": "raise RuntimeError('half-written plugin')\n"},
    )
    with on_sys_path(tmp_path):
        result = CliRunner().invoke(build_skills_app(), ["list", "--json"])
    assert result.exit_code == 0
    assert [row["name"] for row in json.loads(result.stdout)] == BUILTINS
    assert "kix-skill-broken" in result.stderr and "half-written plugin" in result.stderr


def test_cli_duplicate_skill_is_a_one_line_user_error(tmp_path, monkeypatch):
    from kix_cli.cli.errors import KixError

    monkeypatch.setenv("KIX_PLUGINS", "kix-skills,kix-skill-pickup2")
    write_dist(
        tmp_path,
        "kix-skill-pickup2",
        {"pickup2": "kix_pickup2_plugin"},
        {
            "kix_pickup2_plugin.py": (
                "from kix_registry import hookimpl\n"
                "from kix_skills.pickup import Pickup\n"
                "@hookimpl\n"
                "def register_skills(register):\n"
                "    register(Pickup())\n"
            )
        },
    )
    with on_sys_path(tmp_path):
        result = CliRunner().invoke(build_skills_app(), ["list"])
    assert isinstance(result.exception, KixError) and result.exception.exit_code == 1
    message = str(result.exception)
    assert "\n" not in message and "kix-skills" in message and "kix-skill-pickup2" in message
