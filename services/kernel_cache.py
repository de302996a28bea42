"""Where numba caches compiled kernels: one directory per version of the domain sources."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import sys
import time
from pathlib import Path

_PACKAGE = Path(__file__).resolve().parent
_ENV = "NUMBA_CACHE_DIR"
_BASE_ENV = "CAPSTAN_NUMBA_CACHE_BASE"


def sources_digest() -> str:
    """Short hash of every Python source of the package (names and contents)."""
    h = hashlib.sha256()
    for path in sorted(_PACKAGE.rglob("*.py")):
        h.update(str(path.relative_to(_PACKAGE)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def configure_kernel_cache() -> Path:
    """Set ``NUMBA_CACHE_DIR`` to ``<base>/<sources digest>`` and return it.

    ``<base>`` is the ``NUMBA_CACHE_DIR`` given by the environment (e.g. the container's data
    volume), else ``$XDG_CACHE_HOME/capstan/numba`` (``~/.cache/capstan/numba``). The base is
    remembered in ``CAPSTAN_NUMBA_CACHE_BASE``: a child process that inherits the configured
    variable keeps it, one given a new ``NUMBA_CACHE_DIR`` keys that one.
    """
    given = os.environ.get(_ENV)
    remembered = os.environ.get(_BASE_ENV)
    if given and remembered and Path(given).parent == Path(remembered):
        base = remembered  # inherited from a process that configured it already
    else:
        base = given or ""
    if not base:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        base = str(Path(xdg) / "capstan" / "numba")
    os.environ[_BASE_ENV] = base
    target = Path(base) / sources_digest()
    os.environ[_ENV] = str(target)
    config = sys.modules.get("numba.core.config")
    if config is not None:  # numba already imported: its config read the variable already
        config.CACHE_DIR = str(target)  # type: ignore[attr-defined]
    return target


_DIGEST_RE = re.compile(r"^[0-9a-f]{16}$")


def prune_kernel_caches(max_age_s: float, now: float | None = None) -> list[Path]:
    """Mark the configured cache directory as used (its mtime) and remove the directories of
    other source versions not used for ``max_age_s``; returns the removed ones.

    Each upgrade (any source change) adds a directory, so without this the cache grows
    forever. By age rather than by count: several deployments (or a rolling upgrade) may
    share one cache volume, and each live version marks its directory whenever a worker
    starts. Removing one is safe even under a process of that version still running: numba
    finds no cached kernel and compiles it again. Only directories named like a digest are
    touched."""
    current = Path(os.environ.get(_ENV) or configure_kernel_cache())
    base = current.parent
    if not base.is_dir():
        return []
    now = time.time() if now is None else now
    if current.is_dir():
        os.utime(current, (now, now))
    removed = [
        p
        for p in sorted(base.iterdir())
        if p.is_dir()
        and _DIGEST_RE.match(p.name)
        and p != current
        and now - p.stat().st_mtime > max_age_s
    ]
    for path in removed:
        shutil.rmtree(path, ignore_errors=True)
    return removed
