"""Helpers that put fake plugin distributions on ``sys.path`` for discovery tests."""
