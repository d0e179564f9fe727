"""Copy a run's checkpoint into kix_cli/checkpoints/ for `kix eval` to use by default.

Usage: .venv/bin/python scripts/bundle_checkpoint.py RUN.ckpt NAME

The copy keeps the networks, skills, counters and config, and drops the optimiser
states (most of the file; a resumed copy starts fresh Adam moments). The run's CSV is
copied with its charts/* and eval/* rows (what `kix plot` draws), thinned to at most
about 500 logged updates per stage.
"""

from __future__ import annotations

import csv
import sys
from dataclasses import replace
from pathlib import Path

from kix_cli.checkpoint import load_checkpoint, save_checkpoint
from kix_cli.checkpoints import BUNDLED_DIR


def main() -> None:
    if len(sys.argv) != 3:
        sys.exit(__doc__.strip().splitlines()[2])
    source, name = Path(sys.argv[1]), sys.argv[2]
    ckpt = load_checkpoint(source)
    target = BUNDLED_DIR / f"{name}.ckpt"
    save_checkpoint(
        target, replace(ckpt, optimizers={}, extra={**ckpt.extra, "bundled_from": source.name})
    )
    rows = source.with_suffix(".csv")
    if rows.exists():
        with rows.open(newline="") as src:
            reader = csv.reader(src)
            header = next(reader)
            kept = [r for r in reader if r[3].startswith(("charts/", "eval/"))]
        updates: dict[str, list[str]] = {}
        for r in kept:
            frames = updates.setdefault(r[1], [])
            if not frames or frames[-1] != r[2]:
                frames.append(r[2])
        keep = set()
        for stage, frames in updates.items():
            stride = max(1, len(frames) // 500)
            keep.update((stage, f) for f in frames[::stride] + frames[-1:])
        with target.with_suffix(".csv").open("w", newline="") as dst:
            writer = csv.writer(dst)
            writer.writerow(header)
            writer.writerows(r for r in kept if (r[1], r[2]) in keep or r[3].startswith("eval/"))
    print(f"{target}: {target.stat().st_size:,} bytes")


if __name__ == "__main__":
    main()
