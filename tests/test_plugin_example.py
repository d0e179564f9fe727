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
import torch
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


def _skills_cli(monkeypatch, root: Path, plugin: str, module: str, source: str, *args: str):
    """``kix skills ARGS`` with the built-in skills and ``kix-skill-PLUGIN`` (``module``,
    of ``source``) installed under ``root``, and only those selected."""
    monkeypatch.setenv("KIX_PLUGINS", f"kix-skills,kix-skill-{plugin}")
    write_dist(root, f"kix-skill-{plugin}", {plugin: module}, {f"{module}.py": source})
    with on_sys_path(root):
        return CliRunner().invoke(build_skills_app(), list(args))


def test_cli_warns_about_a_broken_plugin_and_lists_the_rest(tmp_path, monkeypatch):
    source = "raise RuntimeError('half-written plugin')\n"
    module = "kix_broken_cli_plugin"
    result = _skills_cli(monkeypatch, tmp_path, "broken", module, source, "list", "--json")
    assert result.exit_code == 0
    assert [row["name"] for row in json.loads(result.stdout)] == BUILTINS
    assert "kix-skill-broken" in result.stderr and "half-written plugin" in result.stderr


def test_cli_duplicate_skill_is_a_one_line_user_error(tmp_path, monkeypatch):
    from kix_cli.cli.errors import KixError

    source = (
        "from kix_registry import hookimpl\n"
        "from kix_skills.pickup import Pickup\n"
        "@hookimpl\n"
        "def register_skills(register):\n"
        "    register(Pickup())\n"
    )
    module = "kix_pickup2_plugin"
    result = _skills_cli(monkeypatch, tmp_path, "pickup2", module, source, "list")
    assert isinstance(result.exception, KixError) and result.exception.exit_code == 1
    message = str(result.exception)
    assert "\n" not in message and "kix-skills" in message and "kix-skill-pickup2" in message


# --- the walkthrough of docs/plugins.md, end to end ---------------------------------------


def test_walkthrough_pretrain_export_transfer_evaluate(tmp_path) -> None:
    """docs/plugins.md's steps 6-9 as a user types them, with the example installed:
    pretrain only the plugin's skill, export it, transfer with it on top of the bundled
    skills, and see the new meta-policy use it. Small frame counts: seconds, not hours."""
    from kix_registry.weights import load_weights

    from kix_cli.checkpoint import load_checkpoint
    from kix_cli.training import bundled_skills_checkpoint
    from tests.conftest import kix_in_process

    site = install_example(tmp_path / "site")
    env = {
        "KIX_PLUGINS": "kix-skills,kix-skill-unblock",
        "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
    }
    run, weights, out = tmp_path / "unblock.ckpt", tmp_path / "weights", tmp_path / "t.ckpt"

    # Pretrain only unblock (the six built-ins are not touched).
    trained = kix_in_process(
        "train", "--agent", "kix-r", "--stage", "skills", "--skill", "unblock",
        "--pretrain-frames", "256", "--skill-eval-episodes", "4", "--envs", "2",
        "--out", str(run), "--json", env=env,
    )  # fmt: skip
    assert trained.returncode == 0, trained.stderr
    stage = load_checkpoint(run).counters["stage_frames"]
    assert set(stage["skills"]) == {"unblock"} and stage["skills"]["unblock"] >= 256
    assert stage["meta"] == 0

    # Export its weights.
    exported = kix_in_process(
        "skills", "export", str(run), "--skill", "unblock", "--out", str(weights), env=env
    )
    assert exported.returncode == 0, exported.stderr
    file = weights / "unblock.kix-r.safetensors"
    assert load_weights(file).metadata.frames == stage["skills"]["unblock"]

    # Transfer with it on top of the bundled skills; evaluate at once.
    result = kix_in_process(
        "transfer", "--skills-from", "bundled", "--skill", f"unblock={file}",
        "--frames", "200", "--envs", "2", "--episodes", "2", "--out", str(out), "--json",
        env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "skills from --skill (frozen): unblock" in result.stderr
    after = load_checkpoint(out)
    assert after.counters["stage_frames"]["skills"] == {}  # nothing pretrained again
    for key, tensor in load_weights(file).module.state_dict().items():
        assert torch.equal(tensor, after.skill_state("unblock")[key])
    bundled = bundled_skills_checkpoint("kix-r")
    for name in BUILTINS:
        for key, tensor in bundled.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key]), name
    assert "unblock" in after.module_specs["meta"]["config"]["interactions"]
    report = json.loads(result.stdout)
    # The new meta-policy recommended unblock and the skill ran: it is in the decisions.
    assert "unblock" in report["eval"]["skill_success"]
    assert any(row["interaction"] == "unblock" for row in report["eval"]["top_recommendations"])
    # Every frame once: the bundled skills' pretraining, unblock's, this meta stage.
    info = json.loads(kix_in_process("ckpt", "info", str(out), "--json", env=env).stdout)
    behind = sum(bundled.skills[name]["frames"] for name in BUILTINS)
    assert info["frames"]["pretraining_inherited"] == behind + stage["skills"]["unblock"]
    assert info["frames"]["in_all"] == report["frames"] + info["frames"]["pretraining_inherited"]


def test_transfer_pretrains_a_plugin_skill_its_source_lacks(tmp_path) -> None:
    """Without --skill the new skill is pretrained first, in the transfer run; the
    source's skills stay frozen and bit-identical (the issue: transfer used to refuse)."""
    from kix_cli.checkpoint import load_checkpoint
    from kix_cli.checkpoints import BUNDLED_DIR
    from tests.conftest import kix_in_process

    site = install_example(tmp_path / "site")
    env = {
        "KIX_PLUGINS": "kix-skills,kix-skill-unblock",
        "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
    }
    out = tmp_path / "t.ckpt"
    result = kix_in_process(
        "transfer", "--skills-from", "kix-r-task0", "--pretrain-frames", "256",
        "--skill-eval-episodes", "4", "--frames", "64", "--envs", "2", "--episodes", "0",
        "--out", str(out), env=env,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "pretrained here first (or give --skill NAME=PATH): unblock" in result.stderr
    source, after = load_checkpoint(BUNDLED_DIR / "kix-r-task0.ckpt"), load_checkpoint(out)
    assert set(after.counters["stage_frames"]["skills"]) == {"unblock"}
    for name in source.skill_names():
        for key, tensor in source.skill_state(name).items():
            assert torch.equal(tensor, after.skill_state(name)[key]), name
    unknown = kix_in_process(
        "transfer", "--skills-from", "bundled", "--skill", "wave=x.safetensors", env=env
    )
    assert unknown.returncode == 2 and "no installed kix-r skill is called 'wave'" in unknown.stderr
