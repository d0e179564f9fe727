"""`kix render`: annotated replays as a GIF or a PNG strip, and refused requests."""

from __future__ import annotations

from tests.conftest import PNG_MAGIC, kix_in_process, one_line


def test_render_writes_an_annotated_gif_and_strip(kix_r_run, tmp_path) -> None:
    from PIL import Image

    out, _ = kix_r_run
    gif = tmp_path / "episode.gif"
    result = kix_in_process("render", "--env", "1dlhb", "--ckpt", str(out), "--max-steps", "12",
                            "--out", str(gif))  # fmt: skip
    assert result.returncode == 0, result.stderr
    with Image.open(gif) as image:
        assert image.n_frames >= 3  # start, some steps, the ending caption
    strip = tmp_path / "planner.png"
    result = kix_in_process("render", "--task", "1", "--ckpt", "planner", "--out", str(strip))
    assert result.returncode == 0 and "reached the goal" in result.stderr
    assert strip.read_bytes()[:8] == PNG_MAGIC


def test_render_refuses_bad_requests(tmp_path) -> None:
    both = kix_in_process(
        "render", "--task", "1", "--env", "1dlhb", "--out", str(tmp_path / "a.gif")
    )
    assert both.returncode == 2 and "exactly one" in both.stderr
    suffix = kix_in_process("render", "--task", "1", "--out", str(tmp_path / "a.mp3"))
    assert suffix.returncode == 2 and ".gif or .png" in suffix.stderr
    # --task is parsed as every command parses it (a string, one line on a bad value)
    task = kix_in_process("render", "--task", "7", "--out", str(tmp_path / "a.gif"))
    assert task.returncode == 2 and one_line(task) == "error: --task must be 0, 1, 2 or 3, got '7'"
    assert not list(tmp_path.iterdir())  # nothing was written
