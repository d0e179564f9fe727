"""Interaction level: the recommender Upsilon that proposes (object, interaction)."""
