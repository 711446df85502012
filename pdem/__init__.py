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


_API = {"load_scene": "api", "Simulation": "api", "open_results": "results", "Results": "results"}


def __getattr__(name):
    """pdem.load_scene, pdem.Simulation, pdem.open_results: imported on first use, so
    `import pdem` stays cheap (and sets the numba cache folder before numba loads)."""
    if name in _API:
        import importlib
        return getattr(importlib.import_module(f".{_API[name]}", __name__), name)
    raise AttributeError(f"module 'pdem' has no attribute {name!r}")


__all__ = ["load_scene", "Simulation", "open_results", "Results", "__version__"]
