"""The viewer in a real headless Chromium against the real API (uvicorn + private Redis).

A plan is seeded the way a worker writes it (real solutions, real anatomy upload); the page
must load without console errors, render the 3D canvas, and update when the next solution
is appended to the plan's event stream. Screenshots are kept under artifacts/.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import redis
from PIL import Image

from schemas.forcemodel import FrictionParameters, PathIn
from services.forcemodel.evaluate import evaluate
from services.stores.anatomies import AnatomyStore
from tests.viewer_data import SeededPlan, anatomy_files, arc_solution, sample_solutions
from tests.viewer_webdriver import Browser, browser_missing_reason

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(browser_missing_reason() is not None, reason=str(browser_missing_reason())),
]

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
BACKGROUND_RGB = (0x8C, 0x93, 0x9C)
"""Clear colour of the 3D view (viewer/src/scene3d.ts)."""


@pytest.fixture(scope="module")
def api(start_api: Callable[..., Any]) -> Any:
    return start_api("api.planning_app:create_app")


@pytest.fixture
def browser(tmp_path: Path) -> Iterator[Browser]:
    with Browser(tmp_path) as b:
        yield b


def severe(entries: list[dict[str, Any]]) -> list[str]:
    return [e["message"] for e in entries if e.get("level") == "SEVERE"]


def canvas_pixels(browser: Browser) -> np.ndarray:
    """RGB pixels of the 3D canvas, cut from a screenshot of the page."""
    rect = browser.execute(
        "const r = document.querySelector('canvas.view3d').getBoundingClientRect();"
        "return [r.left, r.top, r.width, r.height];"
    )
    img = Image.open(io.BytesIO(browser.screenshot_png())).convert("RGB")
    x, y, w, h = (round(v) for v in rect)
    assert w > 200 and h > 200, rect
    return np.asarray(img.crop((x, y, x + w, y + h)))


def frames(browser: Browser) -> int:
    return int(browser.execute("return Number(document.querySelector('.viewbox').dataset.frames);"))


def warm_heat_pixels(px: np.ndarray) -> int:
    """Opaque tube pixels from the light half of inferno (orange to yellow, ~0.7-0.95)."""
    r, g, b = (px[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 200) & (g > 90) & (b < 60)))


def dark_heat_pixels(px: np.ndarray) -> int:
    """Tube pixels from the dark (low-force) end of inferno: black to purple. Nothing else in
    the scene (grey background, reddish obstacles, markers, white box) is that dark."""
    r, g, b = (px[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((g < 40) & (np.maximum(r, b) < 130)))


def cyan_pixels(px: np.ndarray) -> int:
    """The rim drawn around the best path."""
    r, g, b = (px[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r < 100) & (g > 170) & (b > 190)))


def upload_anatomy(
    client: httpx.Client, auth: dict[str, str], redis_client: redis.Redis, tenant: str
) -> str:
    files = anatomy_files()
    resp = client.post(
        "/v1/anatomies",
        headers=auth,
        files=[("files", (name, data, "application/octet-stream")) for name, data, _, _ in files],
        data={"roles": [f[2] for f in files], "structures": [f[3] for f in files]},
    )
    assert resp.status_code == 201, resp.text
    anatomy_id = str(resp.json()["id"])
    # What the prepare-anatomy worker does once the grid is built.
    # (set_status touches only the text client.)
    assert AnatomyStore(redis_client, redis_client).set_status(tenant, anatomy_id, "ready")
    return anatomy_id


def test_plan_viewer_live(
    api: Any, browser: Browser, redis_client: redis.Redis, tenant: str, api_key: Callable[..., str]
) -> None:
    key = api_key(tenant)
    auth = {"Authorization": f"Bearer {key}"}
    with httpx.Client(base_url=api.url, timeout=30) as client:
        anatomy_id = upload_anatomy(client, auth, redis_client, tenant)
        plan = SeededPlan(redis_client, tenant, anatomy_id)
        sols = sample_solutions()
        plan.add(sols[0])
        plan.add(sols[1])

        browser.get(f"{api.url}/v1/plans/{plan.id}/viewer#key={key}")
        browser.wait_for("document.body.dataset.ready === '1'", what="page ready")
        browser.wait_for("document.body.dataset.solutionCount === '2'", what="two stored solutions")
        browser.wait_for("document.body.dataset.meshes === '2'", what="both anatomy meshes")
        browser.wait_for("document.body.dataset.stream === 'open'", what="event stream open")
        # The key left the address bar (kept in session storage only).
        assert "key=" not in browser.execute("return location.href;")
        assert browser.execute("return document.body.dataset.bestIndex;") == "1"
        browser.wait_for(
            "Number(document.querySelector('.viewbox').dataset.frames) > 0", what="a frame"
        )

        px = canvas_pixels(browser)
        differs = np.any(np.abs(px.astype(int) - BACKGROUND_RGB) > 12, axis=-1)
        assert differs.mean() > 0.01, f"canvas looks blank ({differs.mean():.4f} non-background)"
        assert dark_heat_pixels(px) > 30, "no force-coloured tube pixels"
        assert cyan_pixels(px) > 20, "the best path is not highlighted"
        # The legend lists the structures (and the inline spheres); hiding one redraws.
        rows = browser.execute(
            "return [...document.querySelectorAll('.legend-row')].map(r => r.dataset.structure);"
        )
        assert sorted(rows) == ["lung surface", "spheres (1)", "vessel"]
        # Each structure in the colour of what its name says it is (anatomyColours.ts).
        swatches = browser.execute(
            "return Object.fromEntries([...document.querySelectorAll('.legend-row')].map(r =>"
            " [r.dataset.structure, [r.dataset.kind,"
            " getComputedStyle(r.querySelector('.swatch')).backgroundColor]]));"
        )
        assert swatches["vessel"] == ["vessel", "rgb(176, 74, 140)"]
        assert swatches["lung surface"] == ["pleura", "rgb(231, 163, 181)"]
        drawn = frames(browser)
        browser.click(".legend-row[data-structure=vessel] input[type=checkbox]")
        browser.wait_for(f"Number(document.querySelector('.viewbox').dataset.frames) > {drawn}")
        hidden = canvas_pixels(browser)
        assert np.any(np.abs(hidden.astype(int) - px.astype(int)) > 30, axis=-1).sum() > 100
        browser.click(".legend-row[data-structure=vessel] input[type=checkbox]")
        best_before = browser.execute(
            "return document.querySelector('[data-testid=best-cost]').textContent;"
        )

        # A better solution arrives from the "worker": over SSE, without reloading the page.
        drawn = frames(browser)
        plan.add(sols[2])
        browser.wait_for(
            "document.body.dataset.solutionCount === '3'", what="third solution over SSE"
        )
        assert browser.execute("return document.body.dataset.bestIndex;") == "2"
        assert browser.execute("return document.body.dataset.live;") == "1"
        best_after = browser.execute(
            "return document.querySelector('[data-testid=best-cost]').textContent;"
        )
        peak = sols[2].cost.max_normal_force_mN_per_mm
        assert peak is not None
        assert best_after != best_before
        assert f"{float(f'{peak:.3g}'):g}" in best_after, (best_after, peak)
        star = browser.execute(
            "return document.querySelector('tr[data-index=\"2\"] td').textContent;"
        )
        assert "★" in star
        # ... and the 3D view was redrawn with it.
        browser.wait_for(f"Number(document.querySelector('.viewbox').dataset.frames) > {drawn}")
        after = canvas_pixels(browser)
        changed = np.any(np.abs(after.astype(int) - px.astype(int)) > 30, axis=-1)
        assert changed.sum() > 50, "the 3D view did not change for the new best path"
        # The f_perp chart of the (followed) best solution has its curve drawn.
        assert (
            browser.execute(
                "return document.querySelectorAll('[data-testid=chart-f] path').length;"
            )
            >= 1
        )

        plan.finish()
        browser.wait_for("document.body.dataset.status === 'succeeded'", what="final status")
        browser.wait_for("document.body.dataset.stream === 'closed'", what="stream closed")

        ARTIFACTS.mkdir(exist_ok=True)
        (ARTIFACTS / "viewer-plan.png").write_bytes(browser.screenshot_png())
        errors = severe(browser.console())
        assert not errors, errors


def test_plan_viewer_asks_for_key(
    api: Any, browser: Browser, redis_client: redis.Redis, tenant: str, api_key: Callable[..., str]
) -> None:
    """Without #key the page asks (401 from the API), then works with the key typed in."""
    key = api_key(tenant, "plans:read")
    plan = SeededPlan(redis_client, tenant, None)
    plan.add(sample_solutions()[0])
    browser.get(f"{api.url}/v1/plans/{plan.id}/viewer")
    browser.wait_for("document.querySelector('.keyform input') !== null", what="key form")
    browser.execute(
        "const i = document.querySelector('.keyform input'); i.value = arguments[0];"
        "i.form.requestSubmit();",
        key,
    )
    browser.wait_for("document.body.dataset.solutionCount === '1'", what="solution after key")
    # The 401s of the first attempts are the only console errors allowed.
    errors = [m for m in severe(browser.console()) if "401" not in m]
    assert not errors, errors


def test_force_profile_viewer(
    api: Any, browser: Browser, tenant: str, api_key: Callable[..., str]
) -> None:
    key = api_key(tenant, "models:read")
    browser.get(f"{api.url}/v1/force-profiles/viewer#key={key}")
    browser.wait_for("document.body.dataset.ready === '1'", what="page ready")
    doc = json.loads(
        browser.execute("return document.querySelector('[data-testid=path-input]').value;")
    )
    browser.click("[data-testid=evaluate]")
    browser.wait_for("document.body.dataset.evaluations === '1'", what="evaluation drawn")
    page_peak = float(browser.execute("return document.body.dataset.peak;"))

    # Independent check: the same path under the parameters the server resolved.
    with httpx.Client(base_url=api.url, timeout=30) as client:
        resp = client.post(
            "/v1/force-profiles", headers={"Authorization": f"Bearer {key}"}, json=doc
        )
        assert resp.status_code == 200, resp.text
    model = FrictionParameters.model_validate(resp.json()["parameters"]).to_model()
    expected = evaluate(
        PathIn.model_validate(doc["path"]).to_domain(), model
    ).max_normal_force_mN_per_mm
    assert page_peak == pytest.approx(expected, rel=1e-9)

    browser.wait_for(
        "Number(document.querySelector('.viewbox').dataset.frames) > 0", what="a frame"
    )
    px = canvas_pixels(browser)
    assert warm_heat_pixels(px) > 30 and dark_heat_pixels(px) > 30, "no heat-map tube pixels"
    ARTIFACTS.mkdir(exist_ok=True)
    (ARTIFACTS / "viewer-force-profile.png").write_bytes(browser.screenshot_png())
    errors = severe(browser.console())
    assert not errors, errors


def test_length_plan_without_force_model(
    api: Any, browser: Browser, redis_client: redis.Redis, tenant: str, api_key: Callable[..., str]
) -> None:
    """A length plan without friction has no profile: grey tubes, the colour bar says so."""
    key = api_key(tenant, "plans:read")
    plan = SeededPlan(redis_client, tenant, None, objective="length")
    for i in range(3):
        s = arc_solution(i, 0.5 + i, [(20.0, 0.0), (30.0, 0.01), (40.0 - 3 * i, 0.0)])
        plan.add(
            s.model_copy(
                update={
                    "objective": "length",
                    "profile": None,
                    "cost": s.cost.model_copy(update={"max_normal_force_mN_per_mm": None}),
                }
            )
        )
    browser.get(f"{api.url}/v1/plans/{plan.id}/viewer#key={key}")
    browser.wait_for("document.body.dataset.solutionCount === '3'", what="three solutions")
    note = browser.execute("return document.querySelector('[data-testid=colour-bar]').textContent;")
    assert "no force model" in note
    title = browser.execute(
        "return document.querySelector('[data-testid=chart-cost] svg').ariaLabel;"
    )
    assert title == "Best length against time"
    browser.wait_for(
        "Number(document.querySelector('.viewbox').dataset.frames) > 0", what="a frame"
    )
    px = canvas_pixels(browser)
    assert dark_heat_pixels(px) == 0 and warm_heat_pixels(px) == 0  # not a heat map
    assert cyan_pixels(px) > 20
    errors = severe(browser.console())
    assert not errors, errors


def test_plan_viewer_resumes_after_a_redis_outage(
    api: Any,
    browser: Browser,
    redis_server: Any,
    redis_client: redis.Redis,
    tenant: str,
    api_key: Callable[..., str],
) -> None:
    """The API ends the event stream when Redis goes away; the page reconnects with
    Last-Event-ID and gets the solution found meanwhile, once, without a reload."""
    key = api_key(tenant, "plans:read")
    plan = SeededPlan(redis_client, tenant, None)
    sols = sample_solutions()
    plan.add(sols[0])
    browser.get(f"{api.url}/v1/plans/{plan.id}/viewer#key={key}")
    browser.wait_for("document.body.dataset.stream === 'open'", what="event stream open")
    redis_server.stop()
    try:
        browser.wait_for(
            "document.body.dataset.stream === 'reconnecting'", what="reconnecting", timeout_s=30
        )
    finally:
        redis_server.start()
    plan.add(sols[1])
    browser.wait_for(
        "document.body.dataset.solutionCount === '2'", what="solution after outage", timeout_s=40
    )
    browser.wait_for("document.body.dataset.stream === 'open'", what="stream open again")
    plan.add(sols[2])
    browser.wait_for("document.body.dataset.solutionCount === '3'", what="third solution")
    assert browser.execute("return document.querySelectorAll('tr[data-index]').length;") == 3
    assert browser.execute("return document.body.dataset.live;") == "2"
    # Failed requests while Redis was down (503s) are expected; nothing else.
    errors = [m for m in severe(browser.console()) if "503" not in m]
    assert not errors, errors
