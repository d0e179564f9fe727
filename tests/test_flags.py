"""The everyday settings' table (kix_cli/learning/flags.py): every row a real setting,
every flag it makes parsed into its setting, and the model card's highlights and
--resume's option names read from it."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import fields
from typing import Any

import pytest
import tomllib

from kix_cli.learning.flags import (
    BASE_HIGHLIGHTS,
    CONFIG_DEFAULT,
    EVERYDAY,
    FLAGS,
    HIGHLIGHTS,
    Everyday,
    declared,
)
from tests.conftest import kix_in_process


def test_every_row_names_a_setting_once() -> None:
    from kix_cli.learning.settings import PPO_GROUPS, setting_names

    names = setting_names()
    settings = [row.setting for row in EVERYDAY]
    assert [s for s in settings if s not in names] == []
    assert len(set(settings)) == len(settings)
    spellings = [spelling for row in FLAGS for spelling in row.flag.split("/")]
    assert len(set(spellings)) == len(spellings)
    assert all(spelling.startswith("--") for spelling in spellings)
    for row in EVERYDAY:
        assert row.highlight or not row.base, row.setting  # base: which highlights BASE has
        if row.flag is None:  # a highlight only: nothing else would apply to it
            assert row.highlight and not row.help and row.panel is None, row.setting
        else:  # flags set top-level fields (the PPO groups are --set's)
            assert "." not in row.setting and row.setting not in PPO_GROUPS
            assert row.help.endswith("."), row.setting
    assert len(FLAGS) >= 22  # kix train's everyday flags


def test_declared_fields_are_the_config_s() -> None:
    """The flags' types, ranges and defaults are what TrainConfig declares, as the
    settings read them."""
    from kix_cli.learning.config import TrainConfig
    from kix_cli.learning.settings import _declared

    defaults = TrainConfig().to_dict()
    for f in fields(TrainConfig):
        if f.name in ("meta_ppo", "skill_ppo"):
            continue
        kind, valid = _declared(TrainConfig, f)
        read = declared(f.name)
        assert (str(read.kind) if kind == "list[str]" else read.kind.__name__) == kind
        assert read.valid == valid and read.default == defaults[f.name], f.name


def test_building_the_command_line_imports_no_torch() -> None:
    code = (
        "import sys, typer; from kix_cli.cli import build_app; "
        "typer.main.get_command(build_app()); assert 'torch' not in sys.modules, 'torch'"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def _printed(*args: str) -> dict[str, Any]:
    result = kix_in_process("train", *args, "--print-config")
    assert result.returncode == 0, result.stderr
    return tomllib.loads(result.stdout)


def _other_value(row: Everyday, now: Any) -> tuple[list[str], Any]:
    """(the flag typed, the setting it should give): a value the default preset lacks."""
    from kix_cli.envs.catalog import resolve_env
    from kix_cli.learning.choices import CHOICES

    kind = declared(row.setting).kind
    if row.setting == "env":
        return [row.flag, "task2"], resolve_env("task2")
    if row.setting in CHOICES:
        value = next(choice for choice in CHOICES[row.setting] if choice != now)
        return [row.flag, value], value
    if kind is bool:
        on, _, off = row.flag.partition("/")
        if not off:  # a flag without its opposite turns its setting on
            assert now is False
            return [on], True
        return [off if now else on], not now
    if kind is int:
        return [row.flag, str(now + 2)], now + 2
    if kind is float:
        return [row.flag, str(now + 0.25)], now + 0.25
    return [row.flag, "pickup", row.flag, "open"], ["pickup", "open"]


@pytest.mark.parametrize("row", FLAGS, ids=lambda row: row.option)
def test_each_flag_sets_its_setting(row: Everyday) -> None:
    before = _printed()
    typed, wanted = _other_value(row, before[row.setting])
    assert wanted != before[row.setting]
    after = _printed(*typed)
    assert after[row.setting] == wanted
    # Only that setting moves (a preset brings its own values).
    moved = {k for k in before if before[k] != after[k]} - {row.setting}
    assert moved == set() or row.setting == "preset"


def test_flags_defaults_ranges_and_choices_are_the_fields() -> None:
    from typer.testing import CliRunner

    from kix_cli.cli import build_app

    runner = CliRunner()
    shown = runner.invoke(build_app(), ["train", "--help"], env={"COLUMNS": "250"}).output
    for row in FLAGS:
        for spelling in row.flag.split("/"):
            assert spelling in shown
    assert "step|frontier|revisit|directed" in shown and "[default: 16]" in shown
    assert "[default: freeze-skills]" in shown and "[x>=0.0]" in shown
    for typed in (["--envs", "0"], ["--interaction-cost", "-1"], ["--frames", "0"]):
        refused = kix_in_process("train", *typed, "--print-config")
        assert refused.returncode == 2 and typed[0] in refused.stderr, typed  # typer's range
    refused = kix_in_process("train", "--explore-mode", "walk")
    assert refused.returncode == 2
    assert "--explore-mode must be one of step, frontier, revisit, directed, got 'walk'" in (
        refused.stderr
    )
    refused = kix_in_process("train", "--seed", "-1")  # checked by the command, in its words
    assert "--seed must be between 0 and 2147483647, got -1" in refused.stderr


def test_defaults_shown_are_the_config_s() -> None:
    from kix_cli.cli.options import flag_option

    for row in FLAGS:
        default = flag_option(row).default
        if row.default is CONFIG_DEFAULT:
            assert default == declared(row.setting).default, row.setting
        else:
            assert default == row.default


def test_a_typed_preset_beats_the_config_file_s(tmp_path) -> None:
    config_file = tmp_path / "run.toml"
    config_file.write_text('preset = "paper"\nenvs = 4\n')
    printed = _printed("--config", str(config_file), "--preset", "learned")
    assert printed["preset"] == "learned" and printed["mask_unreachable"] is True
    assert printed["envs"] == 4
    assert _printed("--config", str(config_file))["preset"] == "paper"


def test_highlights_and_option_names_come_from_the_table() -> None:
    import kix_cli.cli.guards as guards
    import kix_cli.modelcard as modelcard

    assert modelcard.HIGHLIGHTS == HIGHLIGHTS
    assert tuple(row.setting for row in EVERYDAY if row.highlight) == HIGHLIGHTS
    assert set(HIGHLIGHTS) - set(BASE_HIGHLIGHTS) == modelcard._META_ONLY
    assert {"seed", "frames", "skill_ppo.lr"} <= set(BASE_HIGHLIGHTS)
    assert "meta_ppo.lr" not in BASE_HIGHLIGHTS
    assert guards.CONFIG_FIELDS == {
        "skill_eval_episodes": "pretrain_eval_episodes",
        "skill": "pretrain_only",
    }
    conflicts = guards.resume_conflicts(
        {"skill": ["open"], "skill_eval_episodes": 3},
        {"pretrain_only": [], "pretrain_eval_episodes": 200},
    )
    assert conflicts == [
        "--skill ['open'] (checkpoint: [])",
        "--skill-eval-episodes 3 (checkpoint: 200)",
    ]


def test_transfer_takes_the_table_s_flags() -> None:
    from typer.testing import CliRunner

    from kix_cli.cli import build_app
    from kix_cli.cli.transfer import TRANSFER_FLAGS

    settings = {row.setting for row in EVERYDAY}
    assert all(row.setting in settings for row in TRANSFER_FLAGS)
    shown = CliRunner().invoke(build_app(), ["transfer", "--help"], env={"COLUMNS": "250"}).output
    for row in TRANSFER_FLAGS:
        assert row.option in shown
    assert "[default: 1000000]" in shown and "learned|declared|paper" in shown
