"""`capstan serve`: embedded Redis + APIs + worker, one stdout line per service, clean stop."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[1]
LINE = re.compile(r"^(api|fitting): http://127\.0\.0\.1:(\d+)$")


def _port_open(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.2)
        return s.connect_ex(("127.0.0.1", port)) == 0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_serve_embedded_prints_services_and_stops_cleanly(tmp_path: Path, sig: int) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_") and k != "REDIS_URL"}
    env.update({"CAPSTAN_DATA_DIR": str(tmp_path), "PYTHONUNBUFFERED": "1"})
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "services.cli.main",
            "serve",
            "--api-port",
            "0",
            "--fitting-port",
            "0",
        ],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        lines = []
        assert proc.stdout is not None
        want = 2 if (REPO / "api" / "fitting_app.py").exists() else 1
        for _ in range(want):
            line = proc.stdout.readline().rstrip("\n")
            assert LINE.match(line), (line, proc.stderr.read() if proc.poll() is not None else "")  # type: ignore[union-attr]
            lines.append(line)
        urls = {m.group(1): f"http://127.0.0.1:{m.group(2)}" for m in map(LINE.match, lines) if m}
        assert list(urls)[:1] == ["api"]
        assert httpx.get(urls["api"] + "/healthz").status_code == 200
        r = httpx.get(urls["api"] + "/readyz")
        assert r.status_code == 200, r.text  # embedded Redis and the worker are up
        if "fitting" in urls:
            assert httpx.get(urls["fitting"] + "/healthz").status_code == 200
        r = httpx.get(urls["api"] + "/v1/plans")
        assert r.status_code == 401  # authentication is on by default
        key_file = tmp_path / "bootstrap-key"
        assert key_file.exists() and oct(key_file.stat().st_mode & 0o777) == "0o600"
        token = key_file.read_text().strip()
        assert (
            httpx.get(
                urls["api"] + "/v1/plans", headers={"Authorization": f"Bearer {token}"}
            ).status_code
            == 200
        )
        redis_port = int(
            (tmp_path / "redis" / "redis.conf").read_text().split("\nport ")[1].split()[0]
        )
        assert _port_open(redis_port)

        t0 = time.monotonic()
        proc.send_signal(sig)
        assert proc.wait(30) == 0
        assert time.monotonic() - t0 < 30
        ports = [int(u.rsplit(":", 1)[1]) for u in urls.values()] + [redis_port]
        assert not any(_port_open(p) for p in ports)
        assert (tmp_path / "redis" / "capstan.aof").exists() or (
            tmp_path / "redis" / "appendonlydir"
        ).exists()
        assert proc.stdout.read() == ""  # nothing else on stdout
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
