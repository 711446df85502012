"""Discrete view-factor radiation between particles (dissertation ch. 5).

So far: view factors with the corrected solid angle and nearest-first shadowing
(`view_factors`). The exchange, its coupling to the thermal model and the deeper
halo are not built yet, so scenes accept only `radiation.model = "none"`.
"""
from .view_factors import equal_area_points, view_factors  # noqa: F401
MODELS = ("none",)
