"""Execution level: skills acting with low-level actions on their target object."""
