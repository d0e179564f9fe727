"""The garbage collector's thresholds in kix's hot loops: set for the block, restored
after it, an exception included."""

from __future__ import annotations

import gc

import pytest

from kix_cli.execution.gc_tuning import YOUNG_THRESHOLD, fewer_collections


def test_fewer_collections_raises_the_young_threshold_and_restores_it() -> None:
    before = gc.get_threshold()
    try:
        gc.set_threshold(700, 7, 9)
        with fewer_collections():
            assert gc.get_threshold() == (YOUNG_THRESHOLD, 7, 9)
            with fewer_collections():  # nested, as a bench row inside a run
                assert gc.get_threshold() == (YOUNG_THRESHOLD, 7, 9)
            assert gc.get_threshold() == (YOUNG_THRESHOLD, 7, 9)
        assert gc.get_threshold() == (700, 7, 9)
        with pytest.raises(RuntimeError), fewer_collections():
            raise RuntimeError("a failed tick")
        assert gc.get_threshold() == (700, 7, 9)
    finally:
        gc.set_threshold(*before)


def test_an_evaluation_runs_with_fewer_collections(monkeypatch) -> None:
    """``kix eval``'s play loop runs inside the block (and the thresholds are back
    after it)."""
    import kix_cli.evaluate as evaluate
    from kix_cli.checkpoints import resolve_checkpoint

    seen: list[tuple[int, ...]] = []
    play = evaluate._evaluate_kix

    def recording(*args, **kwargs):
        seen.append(gc.get_threshold())
        return play(*args, **kwargs)

    monkeypatch.setattr(evaluate, "_evaluate_kix", recording)
    before = gc.get_threshold()
    result = evaluate.evaluate_checkpoint(resolve_checkpoint("kix-r-1dlhb"), episodes=2, envs=2)
    assert len(result.seeds) == 2
    assert seen and seen[0][0] == YOUNG_THRESHOLD
    assert gc.get_threshold() == before
