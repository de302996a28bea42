"""``capstan demo --from-volume``: the bundled lung phantom as a hospital would send it (a
NIfTI label volume with its label table and Slicer markups for the target and the insertion)
planned over HTTP, the best needle written as a Slicer markups curve.

It drives a running stack through its public API only, so it shows the calls a client makes.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import httpx

EXAMPLE_DIR = Path(__file__).resolve().parents[2] / "examples" / "lung"
MRK = "application/vnd.slicer.markups+json"
PREPARE_TIMEOUT_S = 900.0
"""Extracting, decimating and certifying the six phantom surfaces (about 430k triangles)
takes minutes on a small machine; longer than this is treated as a stuck worker."""


class DemoError(RuntimeError):
    """The demo cannot go on; the message says why."""


def volume_problem(anatomy_id: str, time_limit_s: float, objective: str) -> dict[str, Any]:
    """The transbronchial scene with its meshes replaced by the uploaded anatomy and its target
    and insertion pose by the markups file (examples/lung/points.mrk.json)."""
    scene: dict[str, Any] = json.loads((EXAMPLE_DIR / "transbronchial.json").read_text())
    scene.pop("meshes", None)
    scene["target"].pop("position_mm", None)
    for key in ("position_mm", "direction"):
        scene["insertion"].pop(key, None)
    markups = json.loads((EXAMPLE_DIR / "points.mrk.json").read_text())
    return {
        **scene,
        "anatomy_id": anatomy_id,
        "markups": {"documents": [markups]},
        "objective": objective,
        "time_limit_s": time_limit_s,
    }


def upload_volume(client: httpx.Client, stop: threading.Event) -> dict[str, Any]:
    """Upload labels.nii.gz with label_table.json; wait until the worker has prepared it."""
    files = [
        (
            "files",
            ("labels.nii.gz", (EXAMPLE_DIR / "labels.nii.gz").read_bytes(), "application/gzip"),
        )
    ]
    form = {"label_table": (EXAMPLE_DIR / "label_table.json").read_text(), "name": "lung phantom"}
    r = client.post("/v1/anatomies", files=files, data=form)
    if r.status_code != 201:
        raise DemoError(f"volume refused: {r.status_code} {r.text}")
    anatomy: dict[str, Any] = r.json()
    print(f"anatomy {anatomy['id']}: extracting surfaces from the label volume...", flush=True)
    deadline = time.monotonic() + PREPARE_TIMEOUT_S
    while anatomy["status"] == "processing":
        if stop.is_set():
            raise DemoError("stopped while the anatomy was being prepared")
        if time.monotonic() > deadline:
            raise DemoError(f"the anatomy was not prepared in {PREPARE_TIMEOUT_S:g} s")
        time.sleep(1.0)
        anatomy = client.get(f"/v1/anatomies/{anatomy['id']}").json()
    if anatomy["status"] != "ready":
        raise DemoError(f"the anatomy failed: {anatomy.get('error')}")
    for s in anatomy["structures"]:
        print(
            f"  {s['name']:<17} {s['role']:<8} {s['triangle_count']:>7} triangles, "
            f"deviation {s['surface_deviation_mm']:.2f} mm",
            flush=True,
        )
    return anatomy


def write_best_curve(client: httpx.Client, plan_id: str, out: Path) -> dict[str, Any]:
    """The plan's best solution as a Slicer markups curve (LPS) in ``out``; the solution."""
    url = f"/v1/plans/{plan_id}/solutions/best"
    r = client.get(url, headers={"Accept": MRK}, timeout=120)
    if r.status_code != 200:
        raise DemoError(f"no best solution to export: {r.status_code} {r.text}")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(r.content)
    best: dict[str, Any] = client.get(url).json()
    return best
