"""The command line: help, errors and exit codes, envs and the planner."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import kix, kix_in_process


def test_help_lists_every_command():
    result = kix("--help")
    assert result.returncode == 0
    for command in ("train", "eval", "transfer", "skills", "envs", "bench", "plan"):
        assert command in result.stdout


def test_building_the_app_imports_neither_torch_nor_minigrid():
    code = (
        "import sys; import kix_cli.cli as c; c.build_app(); "
        "print(sorted(m for m in ('torch', 'minigrid', 'torch_geometric') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_envs_json_lists_tasks_and_transfer_env():
    result = kix_in_process("envs", "--json")
    assert result.returncode == 0
    envs = json.loads(result.stdout)
    assert [e["task"] for e in envs] == [0, 1, 2, 3, None]
    for entry in envs:
        assert set(entry) == {"name", "id", "task", "description", "max_episode_steps"}
    assert {e["name"] for e in envs} >= {"full", "1dlhb"}


def test_envs_table():
    result = kix_in_process("envs")
    assert result.returncode == 0
    assert "ObstructedMaze-1Dlhb" in result.stdout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("plan", "--task", "7"), "--task must be 0, 1, 2, 3 or all"),
        (("plan", "--env", "no-such-env"), "unknown environment 'no-such-env'"),
        (("plan", "--seed", "2147483647", "--episodes", "2"), "--seed + --episodes must be"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message):
    result = kix(*args)
    assert result.returncode == 2
    assert message in result.stderr
    assert "Traceback" not in result.stderr


def test_unknown_option_is_a_usage_error():
    result = kix("plan", "--bogus")
    assert result.returncode == 2
    assert "No such option" in result.stderr


def test_plan_json_reports_steps_and_returns():
    result = kix_in_process("plan", "--task", "1", "--episodes", "2", "--seed", "5", "--json")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    episodes = report["episodes"]
    assert [e["seed"] for e in episodes] == [5, 6]
    (summary,) = report["summary"]
    assert summary["solved"] == 2 and summary["episodes"] == 2
    assert summary["max_steps"] == max(e["steps"] for e in episodes)
    for e in episodes:
        assert e["success"] is True and e["env"] == "KIX/ObstructedMaze-Full-Task1-v0"
        assert 0 < e["episode_return"] < 1 and e["steps"] > 0
        assert "reveal" in e["interactions"]  # the ball is in a box in Task 1


def test_skills_list_through_the_kix_command():
    result = kix_in_process("skills", "list", "--json")
    assert result.returncode == 0, result.stderr
    names = [s["name"] for s in json.loads(result.stdout)]
    assert names[:6] == ["reach", "open", "open-with-key", "reveal", "pickup", "drop"]


def test_unknown_skill_is_one_line_and_exit_2():
    result = kix_in_process("skills", "show", "no-such-skill")
    assert result.returncode == 2
    assert result.stderr.strip().startswith("error: unknown skill 'no-such-skill'")
    assert len(result.stderr.strip().splitlines()) == 1


def test_version_and_shell_completion() -> None:
    from typer.testing import CliRunner

    import kix_cli
    from kix_cli.cli import build_app

    runner = CliRunner()
    result = runner.invoke(build_app(), ["--version"])
    assert result.exit_code == 0 and result.output.startswith(f"kix {kix_cli.__version__}")
    help_text = runner.invoke(build_app(), ["--help"]).output
    assert "--install-completion" in help_text and "--show-completion" in help_text
    train_help = runner.invoke(build_app(), ["train", "--help"], terminal_width=200).output
    assert "kix-r|kix-a|base" in train_help and "local|ray" in train_help  # choices listed
    from kix_cli.cli.options import choices

    assert choices("steps", "decision")["autocompletion"]("de") == ["decision"]


def test_tables_and_help_are_not_cut_when_piped():
    """stdout to a pipe or a file: rich would fall back to 80 columns and cut the
    gymnasium IDs and long option names with an ellipsis."""
    from kix_cli.envs.catalog import ENVS

    env = {"COLUMNS": ""}  # as in a plain shell pipe: nothing sets it
    table = kix("envs", env=env).stdout
    assert all(spec.id in table for spec in ENVS) and "…" not in table
    help_text = kix("transfer", "--help", env=env).stdout
    assert "--overlap-rollouts" in help_text and "--no-overlap-rollouts" in help_text
    narrow = kix("envs", env={"COLUMNS": "60"}).stdout  # an explicit width still wins
    assert max(len(line) for line in narrow.splitlines()) <= 60
