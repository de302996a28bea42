"""numba's kernel cache directory is keyed by the domain sources (stale kernels never load)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from services.kernel_cache import sources_digest

CODE = "import os, services; print(os.environ['NUMBA_CACHE_DIR'])"


def _cache_dir(env: dict[str, str]) -> str:
    out = subprocess.run(
        [sys.executable, "-c", CODE], env=env, capture_output=True, text=True, check=True
    )
    return out.stdout.strip()


def _clean_env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("NUMBA_CACHE_DIR", None)
    env.pop("CAPSTAN_NUMBA_CACHE_BASE", None)
    return env


def test_cache_directory_is_base_plus_sources_digest(tmp_path: Path) -> None:
    env = {**_clean_env(), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert _cache_dir(env) == str(tmp_path / "xdg" / "capstan" / "numba" / sources_digest())
    given = {**_clean_env(), "NUMBA_CACHE_DIR": str(tmp_path / "vol")}
    assert _cache_dir(given) == str(tmp_path / "vol" / sources_digest())


def test_children_keep_an_inherited_directory_and_key_a_new_one(tmp_path: Path) -> None:
    base = tmp_path / "vol"
    inherited = {
        **_clean_env(),
        "NUMBA_CACHE_DIR": str(base / sources_digest()),
        "CAPSTAN_NUMBA_CACHE_BASE": str(base),
    }
    assert _cache_dir(inherited) == str(base / sources_digest())
    fresh = {**inherited, "NUMBA_CACHE_DIR": str(tmp_path / "cold")}
    assert _cache_dir(fresh) == str(tmp_path / "cold" / sources_digest())


def test_digest_changes_with_any_source_byte(tmp_path: Path, monkeypatch: object) -> None:
    import services.kernel_cache as kc

    pkg = tmp_path / "pkg"
    (pkg / "planning").mkdir(parents=True)
    (pkg / "planning" / "a.py").write_text("X = 1\n")
    monkeypatch.setattr(kc, "_PACKAGE", pkg)  # type: ignore[attr-defined]
    first = kc.sources_digest()
    (pkg / "planning" / "a.py").write_text("X = 2\n")
    assert kc.sources_digest() != first


def test_pruning_removes_versions_unused_for_the_max_age_and_marks_the_current(
    tmp_path: Path, monkeypatch: object
) -> None:
    import services.kernel_cache as kc

    now = 2_000_000_000.0
    day_s = 24 * 3600.0
    base = tmp_path / "numba"
    current = base / ("c" * 16)
    ages_days = {"0" * 16: 40, "1" * 16: 31, "2" * 16: 29, "3" * 16: 1}
    for name, age in {**ages_days, current.name: 90, "not-a-version": 90}.items():
        (base / name).mkdir(parents=True)
        os.utime(base / name, (now - age * day_s, now - age * day_s))
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(current))  # type: ignore[attr-defined]
    removed = kc.prune_kernel_caches(30 * day_s, now=now)
    assert removed == [base / ("0" * 16), base / ("1" * 16)]
    left = sorted(p.name for p in base.iterdir())
    assert left == sorted([current.name, "2" * 16, "3" * 16, "not-a-version"])
    assert current.stat().st_mtime == now  # in use: a later pruning keeps it
    assert kc.prune_kernel_caches(2 * day_s, now=now + day_s) == [base / ("2" * 16)]
