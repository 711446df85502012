"""pdem: discrete element simulation of non-isothermal granular flows."""
import hashlib
import os

__version__ = "0.1.0"


def _numba_cache_dir():
    """numba's on-disk cache only notices edits of a kernel's own file, not of the inlined
    laws it calls from other files; keying the cache folder on every source file of the
    project makes a stale kernel impossible."""
    digest = hashlib.sha1(__version__.encode())
    top = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for package in ("pdem", "decomposition", "thermal", "radiation"):
        folder = os.path.join(top, package)
        if not os.path.isdir(folder):
            continue
        for name in sorted(os.listdir(folder)):
            if name.endswith(".py"):
                with open(os.path.join(folder, name), "rb") as fh:
                    digest.update(name.encode() + fh.read())
    base = os.environ.get("XDG_CACHE_HOME", os.path.join(os.path.expanduser("~"), ".cache"))
    return os.path.join(base, "pdem", "numba", digest.hexdigest()[:16])


if "NUMBA_CACHE_DIR" not in os.environ:
    os.environ["NUMBA_CACHE_DIR"] = _numba_cache_dir()
