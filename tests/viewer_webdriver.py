"""A minimal W3C WebDriver client for Debian's chromium + chromedriver (viewer browser tests).

Only what the tests use: navigate, run a script, wait for a condition, click, screenshot, and
read the browser console log. Talking the protocol directly over httpx (already a dependency)
avoids pinning Selenium and its dependency tree for five HTTP calls; the browser is the system
package, never downloaded.
"""

from __future__ import annotations

import base64
import contextlib
import os
import shutil
import signal
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from types import TracebackType
from typing import Any

import httpx

CHROMIUM = Path("/usr/bin/chromium")
CHROMEDRIVER = Path("/usr/bin/chromedriver")

# Flags from the team's brief: headless, no sandbox (root in a container), no network
# chatter, a fresh profile. SwiftShader is opted into explicitly for WebGL without a GPU.
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--enable-unsafe-swiftshader",
    "--use-angle=swiftshader",
    "--window-size=1400,900",
    "--force-device-scale-factor=1",
)


def browser_missing_reason() -> str | None:
    if not CHROMIUM.exists():
        return (
            "Debian chromium not installed (/usr/bin/chromium): "
            "apt-get install -y chromium chromium-driver"
        )
    if not CHROMEDRIVER.exists():
        return (
            "chromedriver not installed (/usr/bin/chromedriver): apt-get install -y chromium-driver"
        )
    return None


class WebDriverError(RuntimeError):
    pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Browser:
    """One chromedriver process + one headless chromium session."""

    def __init__(self, log_dir: Path) -> None:
        self.profile = Path(tempfile.mkdtemp(prefix="capstan-chromium-"))
        self.port = _free_port()
        self.log_path = log_dir / f"chromedriver-{self.port}.log"
        self.driver = subprocess.Popen(
            [str(CHROMEDRIVER), f"--port={self.port}", f"--log-path={self.log_path}"],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.http = httpx.Client(base_url=f"http://127.0.0.1:{self.port}", timeout=60.0)
        self.session: str | None = None
        deadline = time.monotonic() + 20
        while True:
            with contextlib.suppress(httpx.HTTPError):
                if self.http.get("/status").json()["value"].get("ready"):
                    break
            if time.monotonic() > deadline or self.driver.poll() is not None:
                self.close()
                raise WebDriverError("chromedriver did not start")
            time.sleep(0.05)
        caps = {
            "capabilities": {
                "alwaysMatch": {
                    "browserName": "chrome",
                    "goog:chromeOptions": {
                        "binary": str(CHROMIUM),
                        "args": [*CHROMIUM_FLAGS, f"--user-data-dir={self.profile}"],
                    },
                    "goog:loggingPrefs": {"browser": "ALL"},
                    "timeouts": {"script": 30_000, "pageLoad": 60_000},
                }
            }
        }
        try:
            self.session = str(self._call("POST", "/session", caps)["sessionId"])
        except Exception:
            self.close()
            raise

    def _call(self, method: str, path: str, body: dict[str, Any] | None = None) -> Any:
        r = self.http.request(
            method, path, json=body if body is not None else ({} if method == "POST" else None)
        )
        payload = r.json()
        value = payload.get("value")
        if r.status_code != 200:
            msg = value.get("message", "") if isinstance(value, dict) else str(value)
            raise WebDriverError(f"{method} {path}: {r.status_code} {msg[:2000]}")
        return value

    def _s(self, path: str) -> str:
        assert self.session is not None
        return f"/session/{self.session}{path}"

    def get(self, url: str) -> None:
        self._call("POST", self._s("/url"), {"url": url})

    def execute(self, script: str, *args: Any) -> Any:
        return self._call("POST", self._s("/execute/sync"), {"script": script, "args": list(args)})

    def wait_for(self, expression: str, timeout_s: float = 20.0, what: str = "") -> Any:
        """Poll a JavaScript expression until it is truthy; returns its value."""
        deadline = time.monotonic() + timeout_s
        last: Any = None
        while time.monotonic() < deadline:
            last = self.execute(f"return ({expression});")
            if last:
                return last
            time.sleep(0.05)
        state = self.execute("return JSON.stringify(document.body ? document.body.dataset : null);")
        raise AssertionError(
            f"timed out waiting for {what or expression} (last {last!r}; body data {state})"
        )

    def click(self, css: str) -> None:
        el = self._call("POST", self._s("/element"), {"using": "css selector", "value": css})
        ref = next(iter(el.values()))
        self._call("POST", self._s(f"/element/{ref}/click"))

    def screenshot_png(self) -> bytes:
        return base64.b64decode(self._call("GET", self._s("/screenshot")))

    def console(self) -> list[dict[str, Any]]:
        """Browser log entries since the last call (console messages, failed loads, JS errors)."""
        entries: list[dict[str, Any]] = self._call("POST", self._s("/se/log"), {"type": "browser"})
        return entries

    def close(self) -> None:
        if self.session is not None:
            with contextlib.suppress(Exception):
                self._call("DELETE", self._s(""))
            self.session = None
        self.http.close()
        if self.driver.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.driver.pid, signal.SIGTERM)
            try:
                self.driver.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.driver.pid, signal.SIGKILL)
                self.driver.wait(5)
        # Chromium children live in chromedriver's process group (killed above).
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.driver.pid, signal.SIGKILL)
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> Browser:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()
