"""kix: Knowledge-Interaction-eXecution agents for MiniGrid.

Importing the package registers the kix gymnasium IDs (``KIX/ObstructedMaze-*``), so
``gymnasium.make("KIX/ObstructedMaze-Full-Task2-v0")`` works after ``import kix_cli``.
Nothing heavier than gymnasium is imported here: torch and minigrid load on first use.
"""

from kix_cli.envs.catalog import register_envs

__version__ = "0.1.0"

register_envs()
