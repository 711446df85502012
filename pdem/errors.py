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
    """The run cannot go on (unstable integration); the message says what to change.
    `collective`: raised alike on every rank (then only the root prints it and every
    rank returns); otherwise the raising rank prints it and ends the whole job."""

    def __init__(self, message, collective=False):
        super().__init__(message)
        self.collective = collective


class OutputError(Exception):
    """The output folder became unwritable or full; the last checkpoint is intact.
    `collective` as for RunError (a checkpoint failure is; a root-only write is not)."""

    def __init__(self, message, collective=False):
        super().__init__(message)
        self.collective = collective


class CheckpointError(Exception):
    """A checkpoint cannot be resumed from (format version, corrupt file, a physics override)."""
