"""pdem: discrete element simulation of non-isothermal granular flows."""
__version__ = "0.1.0"
