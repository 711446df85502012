"""A testing aid: PDEM_FAIL_AT=RANK:STEP:KIND makes rank RANK fail at the start of
DEM step STEP, so the tests can prove that a failure on one rank ends the whole
job with its message. KIND:
    run_error   a RunError on that rank only (not collective)
    exception   an unexpected exception (RuntimeError)
    nan         a NaN in one owned velocity (the health guard must stop the run)
    disk_full   the next write of results or checkpoints fails with ENOSPC
    kill        SIGKILL to this process (a node lost at a known step)
Unset (the normal case) it costs one attribute test per step."""
import errno
import os
import signal

from .errors import RunError, SceneError

KINDS = ("run_error", "exception", "nan", "disk_full", "kill")


class Fault:
    def __init__(self, rank, step, kind):
        self.rank, self.step, self.kind = rank, step, kind
        self.disk_full = False

    def before_step(self, sim):
        if sim.step_count + 1 != self.step or sim.domain.rank != self.rank:
            return
        if self.kind == "run_error":
            raise RunError(f"injected failure at step {self.step} (PDEM_FAIL_AT)")
        if self.kind == "exception":
            raise RuntimeError(f"injected exception at step {self.step} (PDEM_FAIL_AT)")
        if self.kind == "nan" and sim.state.n_owned:
            sim.state.v[0, 0] = float("nan")
        if self.kind == "disk_full":
            self.disk_full = True
        if self.kind == "kill":
            os.kill(os.getpid(), signal.SIGKILL)


_ACTIVE = None


def from_environment():
    """The fault PDEM_FAIL_AT names, or None. Malformed: a clear one-line error."""
    global _ACTIVE
    text = os.environ.get("PDEM_FAIL_AT")
    if not text:
        _ACTIVE = None
        return None
    parts = text.split(":")
    if len(parts) != 3 or not parts[0].isdigit() or not parts[1].isdigit() or parts[2] not in KINDS:
        raise SceneError("PDEM_FAIL_AT", text, "must be RANK:STEP:KIND with KIND one of " + ", ".join(KINDS))
    _ACTIVE = Fault(int(parts[0]), int(parts[1]), parts[2])
    return _ACTIVE


def check_disk():
    """Called before every write of results or checkpoints: the injected disk fault."""
    if _ACTIVE is not None and _ACTIVE.disk_full:
        raise OSError(errno.ENOSPC, "No space left on device (injected by PDEM_FAIL_AT)")
