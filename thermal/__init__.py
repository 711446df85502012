"""Heat conduction inside particles, transfer to the fluid and through contacts.

Only `model = "none"` exists so far: a scene without thermal physics pays nothing.
The lumped and radial-shell models arrive with the thermal issue.
"""
MODELS = ("none",)
