"""kix_skills: the built-in interaction skills, registered like any third-party plugin."""

__version__ = "0.1.0"
