"""``capstan submit|watch|get`` as real processes against the session's shared stack, and
``capstan keys create --admin`` against the private Redis.

One call runs as a real process (the console entry point); the others run the same command
code in-process. The commands' output is checked against what the API itself answers over
HTTP, and their exit status against the documented codes (docs/cli.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis

from services.settings import get_settings
from services.stores.api_keys import ApiKeyStore
from tests.badinput.support import sphere_scene
from tests.conftest import REPO_ROOT


@dataclass
class Run:
    returncode: int
    stdout: str
    stderr: str


def _capstan(*args: str, env: dict[str, str]) -> Run:
    """The command in-process (the same code as the console script, without an interpreter
    start per call: importing every CLI module costs seconds on a loaded machine)."""
    from typer.testing import CliRunner

    from services.cli.main import app

    unset: dict[str, str | None] = {k: None for k in os.environ if k.startswith("CAPSTAN_")}
    try:
        res = CliRunner().invoke(app, list(args), env={**unset, **env})
    finally:
        get_settings.cache_clear()  # the command may have cached this env's settings
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    return Run(res.exit_code, res.stdout, res.stderr)


def _capstan_process(*args: str, env: dict[str, str]) -> Run:
    out = subprocess.run(
        [sys.executable, "-m", "services.cli.main", *args],
        env={**{k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_")}, **env},
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    return Run(out.returncode, out.stdout, out.stderr)


def _env(url: str, key: str | None) -> dict[str, str]:
    env = {"CAPSTAN_API_URL": url}
    if key is not None:
        env["CAPSTAN_API_KEY"] = key
    return env


@pytest.mark.slow
def test_submit_watch_get_through_the_real_stack(
    planning_service: Any, tenant: str, api_key: Callable[..., str], tmp_path: Path
) -> None:
    url, key = planning_service.api.url, api_key(tenant)
    env = _env(url, key)
    problem = tmp_path / "problem.json"
    problem.write_text(json.dumps(sphere_scene("force", time_limit_s=30, seed=4)))

    sub = _capstan_process("submit", str(problem), "--time-limit", "1.5", env=env)
    assert sub.returncode == 0, sub.stderr
    plan_id = sub.stdout.strip()
    assert sub.stdout == plan_id + "\n"  # only the ID on stdout
    auth = {"Authorization": f"Bearer {key}"}
    with httpx.Client(base_url=url, headers=auth, timeout=30) as c:
        assert c.get(f"/v1/plans/{plan_id}").json()["time_limit_s"] == 1.5

        watch = _capstan("watch", plan_id, "-o", "json", env=env)
        assert watch.returncode == 0, watch.stderr
        events = [json.loads(line) for line in watch.stdout.splitlines()]
        assert events[-1]["event"] == "status" and events[-1]["data"]["final"] is True
        assert events[-1]["data"]["status"] == "succeeded"
        assert f"{plan_id} ended succeeded" in watch.stderr
        solutions = [e["data"] for e in events if e["event"] == "solution"]
        assert solutions == c.get(f"/v1/plans/{plan_id}/solutions").json()["items"]

        text = _capstan("watch", plan_id, env=env)  # the whole stream again, for people
        assert text.returncode == 0
        lines = text.stdout.splitlines()
        # a finished plan's stream keeps its status and solution events, not its progress
        assert len(lines) == len([e for e in events if e["event"] != "progress"])
        assert lines[0] == "status queued: queued"
        assert lines[-1].startswith("status succeeded: ") and lines[-1].endswith("[final]")
        assert sum(line.startswith("solution ") for line in lines) == len(solutions)

        got = _capstan("get", plan_id, env=env)
        assert (
            got.returncode == 0 and json.loads(got.stdout) == c.get(f"/v1/plans/{plan_id}").json()
        )
        best = _capstan("get", plan_id, "--best", env=env)
        assert json.loads(best.stdout) == solutions[-1]
        summary = _capstan("get", plan_id, "-o", "text", env=env).stdout
        assert f"id: {plan_id}\nstatus: succeeded\n" in summary
        assert f"solutions: {len(solutions)}\n" in summary

        # a cancelled plan (queued or just started: it ends cancelled either way) exits 1
        sub = _capstan("submit", str(problem), "-o", "json", env=env)
        queued = json.loads(sub.stdout)
        assert queued["status"] == "queued"
        assert c.post(f"/v1/plans/{queued['id']}/cancel").status_code == 202
        watch = _capstan("watch", queued["id"], env=env)
        assert watch.returncode == 1, (watch.stdout, watch.stderr)
        assert watch.stdout.splitlines()[-1].startswith("status cancelled")


@pytest.mark.slow
def test_client_errors_exit_with_the_documented_codes(
    planning_service: Any, tenant: str, api_key: Callable[..., str], tmp_path: Path
) -> None:
    url = planning_service.api.url
    env = _env(url, api_key(tenant))
    good = tmp_path / "p.json"
    good.write_text(json.dumps(sphere_scene("length")))
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{not json")
    invalid = tmp_path / "invalid.json"
    invalid.write_text(json.dumps({**sphere_scene("length"), "time_limit_s": -1}))
    unknown = "pln_" + "0" * 24
    cases: list[tuple[list[str], dict[str, str], int, str]] = [
        (["submit", str(tmp_path / "missing.json")], env, 2, "cannot read"),
        (["submit", str(bad_json)], env, 2, "is not JSON"),
        (["submit", str(invalid)], env, 2, "HTTP 422"),
        (["submit", str(good)], _env(url, None), 2, "HTTP 401"),
        (["get", unknown], env, 2, "HTTP 404"),
        (["get", "../admin"], env, 2, "not a plan ID"),
        (["watch", unknown, "--output", "yaml"], env, 2, "yaml"),
        (["get", unknown], _env("http://127.0.0.1:9", "k"), 3, "cannot reach"),
        (["get", unknown, "--api-url", "ftp://x"], env, 2, "--api-url"),
    ]
    for args, case_env, code, needle in cases:
        out = _capstan(*args, env=case_env)
        assert out.returncode == code, (args, out.stdout, out.stderr)
        assert out.stdout == "", (args, out.stdout)
        err = out.stderr.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("Error: ") and needle in err[0], (args, err)
    # --api-key beats the environment
    out = _capstan("get", unknown, "--api-key", "cap_key_wrong", env=env)
    assert out.returncode == 2 and "HTTP 401" in out.stderr


def test_keys_create_admin_is_the_first_key_and_only_once(redis_url: str) -> None:
    prefix = "t" + os.urandom(4).hex()  # a keyspace of its own: no other test's admin keys
    env = {"REDIS_URL": redis_url, "CAPSTAN_KEY_PREFIX": prefix}
    first = _capstan("keys", "create", "--admin", env=env)
    assert first.returncode == 0, first.stderr
    token = first.stdout.strip()
    assert first.stdout == token + "\n" and "shown only this once" in first.stderr

    from services.stores.keys import RedisKeys

    client = redis.Redis.from_url(redis_url, decode_responses=True)
    store = ApiKeyStore(client, RedisKeys(prefix))
    principal = store.verify(token)
    assert principal is not None
    assert principal.tenant == "default" and principal.scopes == frozenset({"admin"})

    again = _capstan("keys", "create", "--admin", env=env)
    assert again.returncode == 2 and again.stdout == ""
    assert principal.key_id in again.stderr and "--force" in again.stderr
    assert len(store.list()) == 1  # nothing created

    forced = _capstan("keys", "create", "--admin", "--force", "--tenant", "clinic-b", env=env)
    assert forced.returncode == 0, forced.stderr
    assert sorted(r.tenant for r in store.list()) == ["clinic-b", "default"]
    refused = _capstan("keys", "create", "--admin", "--scopes", "plans:read", env=env)
    assert refused.returncode == 2 and len(store.list()) == 2
    client.close()


def test_a_server_that_is_not_the_planning_api_is_a_server_error(tmp_path: Path) -> None:
    """An --api-url pointing at some other web server: one line and exit 3 (a 200 that is
    not JSON or not an event stream) or 2 (its 404), never a traceback."""
    import functools
    import threading
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer

    plan_id = "pln_" + "1" * 24
    (tmp_path / "v1" / "plans").mkdir(parents=True)
    (tmp_path / "v1" / "plans" / plan_id).write_text("<html>not an API</html>")

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, format: str, *args: Any) -> None:  # stderr is the command's
            pass

    handler = functools.partial(Quiet, directory=str(tmp_path))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        env = _env(f"http://127.0.0.1:{server.server_address[1]}", "cap_key_x")
        for args, code, needle in [
            (["get", plan_id], 3, "did not answer JSON"),
            (["get", plan_id, "--best"], 2, "HTTP 404"),
            (["watch", plan_id], 2, "HTTP 404"),
        ]:
            out = _capstan(*args, env=env)
            assert out.returncode == code, (args, out.stdout, out.stderr)
            err = out.stderr.strip().splitlines()
            assert len(err) == 1 and needle in err[0], (args, err)
    finally:
        server.shutdown()
        server.server_close()
