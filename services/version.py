"""The one version string: the installed distribution's, which pyproject.toml sets."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def capstan_version() -> str:
    """Version of the installed ``capstan`` distribution (``0+unknown`` when run from a tree
    that was never installed)."""
    try:
        return version("capstan")
    except PackageNotFoundError:
        return "0+unknown"
