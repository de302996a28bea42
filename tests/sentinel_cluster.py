"""A real Redis Sentinel set for tests: a primary and a replica (``redis-server``, AOF on) and
three ``redis-sentinel`` processes, on free ports in a tmp dir; every process stopped by its
pid. Needs the ``redis-sentinel`` binary (Debian package ``redis-sentinel``)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import redis

MASTER_NAME = "capstan"


def sentinel_binary() -> str | None:
    return shutil.which("redis-sentinel")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait(pred: object, timeout_s: float, what: str) -> None:
    assert callable(pred)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with contextlib.suppress(redis.RedisError, OSError):
            if pred():
                return
        time.sleep(0.1)
    raise TimeoutError(f"sentinel cluster: {what} after {timeout_s}s")


@dataclass
class SentinelCluster:
    root: Path
    server_ports: list[int] = field(default_factory=list)
    sentinel_ports: list[int] = field(default_factory=list)
    procs: list[subprocess.Popen[bytes]] = field(default_factory=list)
    server_pids: dict[int, int] = field(default_factory=dict)

    @property
    def url(self) -> str:
        hosts = ",".join(f"127.0.0.1:{p}" for p in self.sentinel_ports)
        return f"redis+sentinel://{hosts}/{MASTER_NAME}/0"

    def _spawn(self, args: list[str], name: str) -> None:
        log = (self.root / f"{name}.log").open("wb")
        self.procs.append(
            subprocess.Popen(
                args, cwd=self.root, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
            )
        )
        log.close()

    def start(self) -> None:
        self.server_ports = [_free_port(), _free_port()]
        for i, port in enumerate(self.server_ports):
            d = self.root / f"redis-{port}"
            d.mkdir()
            args = ["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--dir", str(d)]
            args += ["--appendonly", "yes", "--appendfsync", "everysec", "--save", ""]
            if i:
                args += ["--replicaof", "127.0.0.1", str(self.server_ports[0])]
            self._spawn(args, f"redis-{port}")
            self.server_pids[port] = self.procs[-1].pid
        _wait(lambda: self.client(self.server_ports[0]).ping(), 20, "primary up")
        _wait(
            lambda: (
                self.client(self.server_ports[1]).info("replication")["master_link_status"] == "up"
            ),
            20,
            "replica in sync",
        )
        self.sentinel_ports = [_free_port() for _ in range(3)]
        for port in self.sentinel_ports:
            conf = self.root / f"sentinel-{port}.conf"
            conf.write_text(
                f"port {port}\nbind 127.0.0.1\ndir {self.root}\n"
                f"sentinel monitor {MASTER_NAME} 127.0.0.1 {self.server_ports[0]} 2\n"
                f"sentinel down-after-milliseconds {MASTER_NAME} 1000\n"
                f"sentinel failover-timeout {MASTER_NAME} 5000\n"
                f"sentinel parallel-syncs {MASTER_NAME} 1\n"
            )
            self._spawn([str(sentinel_binary()), str(conf)], f"sentinel-{port}")
        _wait(
            lambda: all(
                int(self.client(p).sentinel_master(MASTER_NAME)["num-other-sentinels"]) == 2
                and int(self.client(p).sentinel_master(MASTER_NAME)["num-slaves"]) == 1
                for p in self.sentinel_ports
            ),
            30,
            "sentinels to know each other and the replica",
        )

    def server_pid(self, port: int) -> int:
        return self.server_pids[port]

    def client(self, port: int) -> redis.Redis:
        return redis.Redis(port=port, decode_responses=True, socket_timeout=2)

    def primary_port(self) -> int:
        _host, port = self.client(self.sentinel_ports[0]).sentinel_get_master_addr_by_name(
            MASTER_NAME
        )
        return int(port)

    def stop(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
                p.wait(5)
