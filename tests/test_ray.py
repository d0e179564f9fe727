"""The Ray backend on a real local Ray instance (``ray.init(num_cpus=2)``), no mocks:
overlapped training, resume and evaluation through the command line, an actor killed
mid-run, and the one line without Ray. tests/test_workers.py checks that Ray's shares
equal the same shares collected in this process."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import pytest

from tests.conftest import invoke_kix

ray = pytest.importorskip("ray", reason='the ray extra (pip install -e ".[ray]")')

from kix_cli.learning.config import make_config  # noqa: E402
from kix_cli.training import TrainingRun  # noqa: E402

TINY_META = {
    "agent": "kix-r",
    "env": "KIX/ObstructedMaze-1Dlhb-v0",
    "frames": 600,
    "envs": 4,
    "rollout_workers": 2,
    "pretrain_frames": 0,
    "pretrain_eval_episodes": 0,
    "exp_size": 64,
}


pytestmark = pytest.mark.usefixtures("local_ray")  # tests/conftest.py


@pytest.mark.slow  # ~1 min on two cores; tests/test_workers.py trains through the CLI on Ray
def test_train_resume_and_evaluate_through_the_command_line(tmp_path: Path) -> None:
    """Overlapped rollouts on --backend ray: an actor collects while this process
    updates; the checkpoint keeps the setting and the resumed run overlaps again."""
    out = tmp_path / "r.ckpt"
    common = ["--backend", "ray", "--json"]
    first = invoke_kix(
        "train", "--agent", "kix-r", "--env", "1dlhb", "--skills-from", "bundled",
        "--frames", "200", "--envs", "2", "--overlap-rollouts", "--out", str(out), *common,
    )  # fmt: skip
    assert first.exit_code == 0, first.output
    assert json.loads(first.stdout)["frames"] >= 200
    resumed = invoke_kix("train", "--resume", str(out), "--frames", "400", *common)
    assert resumed.exit_code == 0, resumed.output
    assert json.loads(resumed.stdout)["frames"] >= 400
    csv_frames = [
        int(line.split(",")[2]) for line in out.with_suffix(".csv").read_text().splitlines()[1:]
    ]
    assert csv_frames == sorted(csv_frames) and csv_frames[-1] >= 400  # one continued log

    episodes = ["--ckpt", str(out), "--env", "1dlhb", "--episodes", "4", "--envs", "2", "--json"]
    on_ray = invoke_kix("eval", *episodes, "--backend", "ray", "--workers", "2")
    local = invoke_kix("eval", *episodes, "--workers", "1")
    assert on_ray.exit_code == 0 and local.exit_code == 0, on_ray.output + local.output
    assert json.loads(on_ray.stdout) == json.loads(local.stdout)  # identical to a local run


@pytest.mark.slow  # ~1 min; tests/test_workers.py replaces a killed overlapped actor
def test_a_killed_actor_is_replaced_and_collection_goes_on(tmp_path: Path) -> None:
    from kix_cli.learning import ray_rollouts
    from kix_cli.training.stages import ray_meta_rollouts

    config = make_config(**{**TINY_META, "rollout_workers": 3})  # this process + 2 actors
    run = TrainingRun(config, tmp_path / "k.ckpt")
    rollouts = ray_meta_rollouts(run, local=lambda: "this process's share")
    try:
        first = rollouts.collect()
        assert len(first) == 3 and first[0] == "this process's share"
        assert rollouts.bytes_per_update > 0
        before = rollouts.pids()
        os.kill(before[0], signal.SIGKILL)
        shares = rollouts.collect()[1:]  # the dead actor's share comes from a new one
        assert len(shares) == 2 and all(share[3] > 0 for share in shares)  # frames
        assert rollouts.restarts == 1
        after = rollouts.pids()
        assert after[0] != before[0] and after[1] == before[1]
        # Past the limit the run stops with one clear error, and never hangs.
        os.kill(after[1], signal.SIGKILL)
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(ray_rollouts, "MAX_RESTARTS", 1)
            with pytest.raises(ray_rollouts.CollectorError, match="died 2 times"):
                rollouts.collect()
    finally:
        rollouts.close()


def test_without_ray_the_backend_says_how_to_install_it(tmp_path: Path, monkeypatch) -> None:
    from kix_registry.errors import UserError

    # A run saved with two rollout workers, before Ray goes missing.
    old = tmp_path / "old.ckpt"
    config = make_config(agent="base", frames=64, envs=2, rollout_workers=2)
    TrainingRun(config, old).save()
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now raises ImportError
    out = tmp_path / "none.ckpt"
    train = ["train", "--env", "1dlhb", "--frames", "64", "--out", str(out)]
    for asked, line in [
        (["--backend", "ray"], "--backend ray needs Ray"),
        (["--rollout-workers", "2"], "--rollout-workers 2 collects in Ray actors and needs Ray"),
        (["--overlap-rollouts"], "--overlap-rollouts collects in Ray actors and needs Ray"),
    ]:
        result = invoke_kix(*train, *asked)
        assert isinstance(result.exception, UserError), result.output
        message = str(result.exception)
        assert message.startswith(line) and "\n" not in message, message
        assert 'pip install -e ".[ray]"' in message
        assert not out.exists()
    transfer = ["transfer", "--skills-from", "bundled", "--out", str(out), "--overlap-rollouts"]
    message = str(invoke_kix(*transfer).exception)
    assert message.startswith("--overlap-rollouts collects in Ray actors") and not out.exists()
    resumed = invoke_kix("train", "--resume", str(old), "--frames", "128")
    assert str(resumed.exception).startswith(f"{old} runs with --rollout-workers 2, which")
    address = invoke_kix("eval", "--env", "1dlhb", "--ray-address", "auto")
    assert "--ray-address needs --backend ray" in str(address.exception)


@pytest.mark.slow  # a second Ray start, in a fresh process: ~30 s
def test_local_ray_workers_run_at_the_drivers_priority() -> None:
    """Ray starts workers 15 nice levels down by default; kix's collectors are half of
    a run and must not lose their core to whatever else runs on the machine."""
    import subprocess

    script = (
        "import os\n"
        "from kix_cli.learning.ray_rollouts import start_ray\n"
        "ray = start_ray(num_cpus=1)\n"
        "niceness = ray.get(ray.remote(lambda: os.nice(0)).remote())\n"
        "print(os.nice(0), niceness)\n"
        "ray.shutdown()\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          timeout=180)  # fmt: skip
    assert done.returncode == 0, done.stderr
    driver, worker = done.stdout.split()[-2:]
    assert worker == driver
