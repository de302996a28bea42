"""Regenerate requirements.lock, the run-time lock, with hashes: ``python tools/lock.py``.

Resolves ``[project].dependencies`` of pyproject.toml with pip-tools (``pip-compile``, pinned
in requirements-dev.lock) against PyPI and writes every package of the run-time tree pinned,
each with the sha256 of every file PyPI has for that version (so ``pip install
--require-hashes -r requirements.lock`` works on any platform PyPI has wheels for, and from
the source distribution where it has none).

Deterministic: a pin already in requirements.lock is kept as long as pyproject.toml allows
it, so re-running after a merge only adds what the merged branches added (their new pins,
hashed). ``--upgrade`` resolves every package afresh instead; ``--check`` fails (exit 1)
when the lock is not what this script would write, without changing it.

Runs with this machine's pip configuration ignored (config files, ``PIP_*`` variables but
the certificate bundle): an extra index or a local wheel directory must not decide what the
lock says. The dev lock (requirements-dev.lock: tests, linters) stays a plain pinned list
installed on top of this one.
"""

from __future__ import annotations

import filecmp
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
LOCK = ROOT / "requirements.lock"
INDEX_URL = "https://pypi.org/simple"
COMMAND = "python tools/lock.py"


def _pip_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_") or k == "PIP_CERT"}
    env["PIP_CONFIG_FILE"] = os.devnull  # pip then reads no configuration file at all
    env["CUSTOM_COMPILE_COMMAND"] = COMMAND  # the command the lock's header names
    return env


def compile_lock(output: Path, *, upgrade: bool = False) -> None:
    cmd = [
        sys.executable,
        "-m",
        "piptools",
        "compile",
        "--quiet",
        "--generate-hashes",
        "--strip-extras",
        "--no-emit-index-url",
        "--no-emit-trusted-host",
        "--index-url",
        INDEX_URL,
        "--allow-unsafe",
        "--output-file",
        str(output),
        str(ROOT / "pyproject.toml"),
    ]
    if upgrade:
        cmd.append("--upgrade")
    subprocess.run(cmd, cwd=ROOT, env=_pip_env(), check=True)


def main(argv: list[str]) -> int:
    upgrade = "--upgrade" in argv
    if "--check" not in argv:
        compile_lock(LOCK, upgrade=upgrade)
        print(f"wrote {LOCK.relative_to(ROOT)}")
        return 0
    with tempfile.TemporaryDirectory() as tmp:
        candidate = Path(tmp) / LOCK.name
        shutil.copyfile(LOCK, candidate)
        compile_lock(candidate, upgrade=upgrade)
        if filecmp.cmp(candidate, LOCK, shallow=False):
            print(f"{LOCK.relative_to(ROOT)} is up to date")
            return 0
        print(f"{LOCK.relative_to(ROOT)} is out of date: run `{COMMAND}`", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
