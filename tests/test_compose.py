"""docker-compose.yml and Dockerfile name only things that exist (Docker does not run here)."""

from __future__ import annotations

import importlib
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from services.settings import Settings

REPO = Path(__file__).resolve().parents[1]
COMPOSE = yaml.safe_load((REPO / "docker-compose.yml").read_text())
SERVICES: dict[str, Any] = COMPOSE["services"]
APP_SERVICES = ["api", "fitting", "worker-planning", "worker-fitting"]


def _option(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


def check_command(argv: list[str]) -> None:
    """Assert that the program and every module/object it names exist in the project."""
    prog = argv[0]
    if prog == "uvicorn":
        module, _, attr = _option(argv, "--factory").partition(":")
        app_factory = getattr(importlib.import_module(module), attr)
        assert callable(app_factory)
    elif prog == "celery":
        from celery import Celery

        mod = importlib.import_module(_option(argv, "-A"))
        app = getattr(mod, "app", None) or mod.celery
        assert isinstance(app, Celery)
        assert argv[argv.index("-A") + 2] == "worker"
        if "-Q" in argv:
            known = {q.name for q in app.conf.task_queues}
            assert set(_option(argv, "-Q").split(",")) <= known
    elif prog == "python":
        if argv[1] == "-m":
            assert importlib.util.find_spec(argv[2]) is not None, argv[2]
        elif argv[1] == "-c":
            compile(argv[2], "<healthcheck>", "exec")
            for line in argv[2].split(";"):
                if line.strip().startswith("import "):
                    importlib.import_module(line.split()[1])
        else:
            raise AssertionError(f"unexpected python invocation {argv}")
    elif prog == "capstan":
        from services.cli.main import app as cli

        names = {c.name for c in cli.registered_commands}
        assert argv[1] in names, argv
    else:
        raise AssertionError(f"{prog} is not a program this project provides")
    assert Path(sys.executable).parent.joinpath(prog).exists() or prog == "python", prog


def test_redis_is_durable_and_never_evicts() -> None:
    redis = SERVICES["redis"]
    cmd = redis["command"]
    assert cmd[0] == "redis-server"
    assert _option(cmd, "--appendonly") == "yes"
    assert _option(cmd, "--appendfsync") == "everysec"
    assert _option(cmd, "--maxmemory-policy") == "noeviction"
    assert redis["healthcheck"]["test"][1:] == ["redis-cli", "ping"]


@pytest.mark.parametrize("name", APP_SERVICES)
def test_service_commands_exist(name: str) -> None:
    svc = SERVICES[name]
    check_command(svc["command"])
    test = svc["healthcheck"]["test"]
    assert test[0] == "CMD"
    check_command(test[1:])
    assert svc["depends_on"]["redis"]["condition"] == "service_healthy"


@pytest.mark.parametrize("name", APP_SERVICES)
def test_settings_come_from_env_and_validate(name: str, monkeypatch: pytest.MonkeyPatch) -> None:
    env: dict[str, str] = SERVICES[name]["environment"]
    assert env["REDIS_URL"].startswith("redis://redis:")
    fields = set(Settings.model_fields)
    for key, value in env.items():
        if key == "REDIS_URL":
            continue
        assert key.startswith("CAPSTAN_"), key
        assert key.removeprefix("CAPSTAN_").lower() in fields, f"{key} is not a setting"
        monkeypatch.setenv(key, str(value))
    monkeypatch.setenv("REDIS_URL", env["REDIS_URL"])
    s = Settings()
    assert s.redis_url == env["REDIS_URL"]


def test_every_service_has_a_healthcheck() -> None:
    assert set(SERVICES) == {"redis", *APP_SERVICES}
    for name, svc in SERVICES.items():
        assert svc.get("healthcheck", {}).get("test"), name


def test_dockerfile_copies_existing_paths_and_runs_a_real_command() -> None:
    lines = (REPO / "Dockerfile").read_text().splitlines()
    for line in lines:
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (REPO / src).exists(), src
        if line.startswith("CMD "):
            import json

            check_command(json.loads(line[4:]))


@pytest.mark.slow
def test_worker_healthcheck_against_a_live_worker(
    planning_service: Any, service_env: dict[str, str]
) -> None:
    cmd = shlex.split("python -m worker.healthcheck planning")
    ok = subprocess.run([sys.executable, *cmd[1:]], env=service_env, cwd=REPO, capture_output=True)
    assert ok.returncode == 0, ok.stderr
    bad = subprocess.run(
        [sys.executable, "-m", "worker.healthcheck", "no-such-queue"],
        env=service_env,
        cwd=REPO,
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 1 and "no live worker" in bad.stderr
