"""Errors a user can fix. The CLI prints them as one line and exits 2."""


class SceneError(Exception):
    """A scene key has a bad value: names the key, the value and what is allowed."""

    def __init__(self, key, value, allowed):
        self.key = key
        self.value = value
        self.allowed = allowed
        super().__init__(f"scene error: {key} = {value!r}: {allowed}")


class InputFileError(Exception):
    """A particle file named by the scene cannot be read."""


class RunError(Exception):
    """The run cannot go on (unstable integration); the message says what to change."""
