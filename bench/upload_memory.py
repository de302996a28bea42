"""Peak memory of a planning API process under parallel maximum-size mesh uploads.

Starts an embedded Redis and one planning API (uvicorn, authentication off, no worker: the
uploads' preparation tasks just wait in the queue) from ``--repo`` (default: this checkout;
point it at a worktree of another revision to compare), writes one binary STL of about
``--mb`` MB (a closed icosphere, near the default body and triangle caps) to a temporary
directory, and sends ``--uploads`` uploads of it at once. A sampler reads the API process's
resident set size (psutil) every ``--sample-ms`` ms throughout.

Prints the RSS before the uploads, the peak during them, the RSS ``--settle-s`` s after the
last one, the uploads' status codes and wall time, and the command line.

    .venv/bin/python bench/upload_memory.py --uploads 8
    .venv/bin/python bench/upload_memory.py --uploads 8 --repo /tmp/base
"""

from __future__ import annotations

import argparse
import os
import shlex
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import psutil

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from services.stores.embedded import EmbeddedRedis  # noqa: E402

MB = 1024 * 1024


def write_stl(path: Path, target_bytes: int) -> int:
    """A closed icosphere of at most ``target_bytes`` bytes as binary STL; its triangles."""
    import trimesh

    sub = 0
    while 84 + 50 * 20 * 4 ** (sub + 1) <= target_bytes:
        sub += 1
    mesh = trimesh.creation.icosphere(subdivisions=sub, radius=40.0)
    tris = mesh.triangles.astype("<f4")
    n = len(tris)
    record = np.zeros(n, dtype=[("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    record["normal"] = mesh.face_normals.astype("<f4")
    record["v"] = tris
    with path.open("wb") as fh:
        fh.write(b"capstan upload-memory bench".ljust(80, b" "))
        fh.write(np.uint32(n).tobytes())
        fh.write(record.tobytes())
    return n


def rss_tree(proc: psutil.Process) -> int:
    total = 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            continue
    return total


def main() -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repo", type=Path, default=REPO, help="checkout whose API is measured")
    ap.add_argument("--uploads", type=int, default=8)
    ap.add_argument("--mb", type=float, default=63.5, help="STL size in MiB (upper bound)")
    ap.add_argument("--sample-ms", type=float, default=20.0)
    ap.add_argument("--settle-s", type=float, default=5.0)
    args = ap.parse_args()

    with tempfile.TemporaryDirectory(prefix="capstan-upload-mem-") as tmp_s:
        tmp = Path(tmp_s)
        stl = tmp / "big.stl"
        triangles = write_stl(stl, int(args.mb * MB))
        size = stl.stat().st_size
        redis_server = EmbeddedRedis(tmp / "redis")
        redis_server.start()
        sock = socket.socket()
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
        env = {k: v for k, v in os.environ.items() if not k.startswith("CAPSTAN_")}
        env.update(
            REDIS_URL=redis_server.url,
            CAPSTAN_DATA_DIR=str(tmp / "data"),
            CAPSTAN_AUTH_DISABLED="1",
            CAPSTAN_LOG_LEVEL="warning",
            PYTHONPATH=str(args.repo),
        )
        api = subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--factory", "api.planning_app:create_app",
             "--fd", str(sock.fileno()), "--log-level", "warning", "--no-access-log"],
            cwd=args.repo, env=env, pass_fds=(sock.fileno(),), start_new_session=True,
            stdout=subprocess.DEVNULL, stderr=(tmp / "api.log").open("wb"),
        )  # fmt: skip
        sock.close()
        url = f"http://127.0.0.1:{port}"
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(url + "/healthz", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline or api.poll() is not None:
                    print((tmp / "api.log").read_text()[-2000:])
                    raise SystemExit("the API did not start")
                time.sleep(0.2)
            proc = psutil.Process(api.pid)
            before = rss_tree(proc)
            peak = [before]
            stop = threading.Event()

            def sample() -> None:
                while not stop.is_set():
                    peak[0] = max(peak[0], rss_tree(proc))
                    stop.wait(args.sample_ms / 1000)

            sampler = threading.Thread(target=sample, daemon=True)
            sampler.start()
            data = stl.read_bytes()

            def upload(i: int) -> int:
                r = httpx.post(
                    url + "/v1/anatomies",
                    files=[("files", (f"big{i}.stl", data, "model/stl"))],
                    data={"roles": ["obstacle"], "structures": [f"big{i}"]},
                    timeout=600,
                )
                return r.status_code

            t0 = time.monotonic()
            with ThreadPoolExecutor(args.uploads) as pool:
                codes = list(pool.map(upload, range(args.uploads)))
            wall_s = time.monotonic() - t0
            time.sleep(args.settle_s)
            stop.set()
            sampler.join()
            after = rss_tree(proc)
        finally:
            os.killpg(api.pid, 15)
            api.wait(30)
            redis_server.stop()

    print(f"repo: {args.repo}")
    print(f"file: {size / MB:.1f} MiB binary STL, {triangles} triangles")
    print(f"uploads: {args.uploads} in parallel, status codes {dict(Counter(codes))}, "
          f"{wall_s:.1f} s wall")  # fmt: skip
    print(f"API RSS before: {before / MB:.0f} MiB")
    print(f"API RSS peak:   {peak[0] / MB:.0f} MiB")
    print(f"API RSS {args.settle_s:g} s after: {after / MB:.0f} MiB")
    print("command: " + shlex.join([sys.executable, *sys.argv]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
