"""Discrete view-factor radiation between particles.

Only `model = "none"` exists so far; it adds no halo width and no cost.
"""
MODELS = ("none",)
