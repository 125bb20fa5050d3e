"""The replay viewer end to end in a real browser: the episode page's "Open in replay viewer" button, the
real ``GET /api/v1/viewer/link``, the ``/viewer/`` proxy (ticket → cookie → viser's page and websocket)
and the real viser process that ``live_server`` runs beside the service (docs/viewer.md).

Its screenshot (``viewer``) is the README's.
"""

from __future__ import annotations

import io
import re
import time
from collections.abc import Callable
from typing import TypeVar
from urllib.parse import urlsplit

import pytest
from PIL import Image, ImageStat
from playwright.sync_api import Page, expect
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError
from sqlalchemy import func, select

from backend import models
from tests.waiting import HANG_BOUND_MS

T = TypeVar("T")
VIEWPORT_H = 768  # conftest's VIEWPORT
SCENE_TIMEOUT_MS = HANG_BOUND_MS  # a hang bound: the first websocket message carries every step's wire, big on a busy machine


CHARTS = """() => Object.values(window.__viserTestpoints?.uplots ?? {})
    .map(t => [t.chart.data[0].length, t.chart.scales.x.min, t.chart.scales.x.max])"""


def episode_to_open(live_server) -> tuple[int, int | None]:
    """(episode, newest model with TD errors for it): the episode with the most TD errors of the newest model
    that has any (e.g. after the smoke job of test_pages.py), else the first episode and no model."""
    TD = models.TDError
    with live_server.runtime.sessions() as db:
        model_id = db.scalar(select(func.max(TD.model_id)))
        if model_id is not None:
            episode_id = db.scalar(select(TD.episode_id).where(TD.model_id == model_id).group_by(TD.episode_id)
                                   .order_by(func.count().desc(), TD.episode_id).limit(1))
            return int(episode_id), int(model_id)
    r = live_server.api("GET", "/episodes", params={"limit": 1})
    assert r.status_code == 200, r.text
    return r.json()["items"][0]["id"], None


def canvas_png(tab: Page) -> bytes:
    """The scene's canvas as PNG; b"" where it did not hold still for a screenshot within 5 s (viser
    redraws it, and a busy machine draws slowly), so that ``wait_for`` polls again until its deadline."""
    try:
        return tab.locator("canvas").first.screenshot(timeout=5_000)
    except PlaywrightTimeoutError:
        return b""


def is_blank(png: bytes) -> bool:
    """One flat colour (what a canvas shows when WebGL drew nothing)."""
    stat = ImageStat.Stat(Image.open(io.BytesIO(png)).convert("L"))
    return stat.stddev[0] < 1.0


def splat_sorter_eval(e) -> bool:
    """The one error viser's page shows under the service's policy, and no fault: its bundle builds the
    Gaussian-splat sorter at load, splats or not (an Emscripten module whose embind glue calls
    ``Function(...)``), and the page's policy allows no eval (``backend/viewer/csp.py``). The viewer draws
    no splats; ``tests/backend/test_viewer_hardening.py`` checks that nothing else is refused."""
    return str(e.message).startswith("Evaluating a string as JavaScript violates") and "wasm-function" in (e.stack or "")


def wait_for(tab: Page, check: Callable[[], T], what: str, timeout_s: float = SCENE_TIMEOUT_MS / 1000) -> T:
    """Poll ``check`` until it gives something true; fail naming ``what`` if it never does."""
    deadline = time.monotonic() + timeout_s
    while not (got := check()):
        if time.monotonic() > deadline:
            pytest.fail(f"waited {timeout_s:.0f} s for {what}")
        tab.wait_for_timeout(250)
    return got


def test_open_the_real_replay_viewer_from_the_episode_page(signed_in_page: Page, live_server, browser,
                                                           shot) -> None:
    page = signed_in_page
    episode_id, model_id = episode_to_open(live_server)
    length = live_server.api("GET", f"/episodes/{episode_id}").json()["length"]
    assert length >= 4, length

    sockets: list[str] = []  # every websocket any tab of this context opens (the new tab's included)
    page.context.on("page", lambda p: p.on("websocket", lambda ws: sockets.append(ws.url)))
    page.goto(f"/ui/episode.html?id={episode_id}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    if model_id is not None:  # the page offers the newest model with TD errors, and passes it on to the viewer
        expect(page.get_by_label("TD error of")).to_have_value(str(model_id))
    with page.context.expect_page() as new_tab:
        page.get_by_role("button", name=re.compile("Open in replay viewer")).click()
    tab = new_tab.value
    errors: list[str] = []
    tab.on("pageerror", lambda e: None if splat_sorter_eval(e) else errors.append(str(e)))

    # The ticket was swapped for the cookie: the address holds the preselection as a path, no ticket.
    want = f"/viewer/episode/{episode_id}/" + (f"model/{model_id}/" if model_id is not None else "")
    tab.wait_for_url(lambda u: urlsplit(u).path == want)
    origin = urlsplit(live_server.url).netloc
    assert urlsplit(tab.url).netloc == origin and "ticket" not in tab.url, tab.url
    assert "casog_viewer" not in tab.evaluate("document.cookie")  # HttpOnly: no page script reads it
    [cookie] = [c for c in tab.context.cookies() if c["name"] == "casog_viewer"]
    assert (cookie["path"], cookie["httpOnly"], cookie["sameSite"]) == ("/viewer", True, "Strict")

    # viser's GUI, filled by the viewer for this tab over the proxied websocket.
    expect(tab.get_by_label("Episode A")).to_have_value(re.compile(f"^#{episode_id} "), timeout=SCENE_TIMEOUT_MS)
    if model_id is not None:
        expect(tab.get_by_label("TD model")).not_to_have_value("(none)")
        expect(tab.get_by_text(re.compile(r"^TD colours: 0 \(violet\)"))).to_be_visible()
    else:
        expect(tab.get_by_text("No TD model chosen: trajectory grey")).to_be_visible()
    assert sockets and all(urlsplit(u).netloc == origin and urlsplit(u).path.startswith("/viewer/")
                           for u in sockets), sockets
    slider = tab.get_by_role("slider")
    expect(slider).to_have_attribute("aria-valuemax", str(length))
    step = tab.locator("table tbody tr").filter(has=tab.get_by_role("cell", name="A", exact=True)).locator("td").nth(1)
    expect(step).to_have_text(f"0/{length}")

    # The four charts span the whole episode (read through viser's own test hook on its uPlot charts).
    whole = [[length + 1, 0, length]] * 4  # per chart: points, x from, x to
    wait_for(tab, lambda: tab.evaluate(CHARTS) == whole, f"charts over steps 0..{length}")

    # The scene is drawn (WebGL; software rendering in headless chromium) ...
    at_start = wait_for(tab, lambda: (png := canvas_png(tab)) and not is_blank(png) and png, "a drawn scene")

    # ... Play moves the step on by itself, Pause stops it ...
    tab.get_by_role("button", name="Play").click()
    pause = tab.get_by_role("button", name="Pause")
    expect(pause).to_be_visible()
    expect(step).not_to_have_text(f"0/{length}")
    pause.click()
    expect(tab.get_by_role("button", name="Play")).to_be_visible()
    expect(step).to_have_text(re.compile(rf"^([1-9]\d*)/{length}$"))

    # ... and the slider's number box sets it (not the slider's arrow keys: viser's camera takes those too):
    # back to the start, then on to two thirds of the episode, where the wire is well in (the README's picture).
    box = tab.get_by_role("textbox")  # the slider's number box, the GUI's only text field
    expect(box).to_have_count(1)
    box.fill("0")
    box.press("Enter")
    expect(step).to_have_text(f"0/{length}")
    to = 2 * length // 3
    box.fill(str(to))
    box.press("Enter")
    expect(slider).to_have_attribute("aria-valuenow", str(to))
    expect(step).to_have_text(f"{to}/{length}")
    wait_for(tab, lambda: (png := canvas_png(tab)) and png != at_start, "the scene to change with the step")  # wire, tip
    wait_for(tab, lambda: (png := canvas_png(tab)) and png == canvas_png(tab), "the scene to settle")

    notice = tab.locator(".mantine-Notification-root").filter(has_text="Software WebGL rendering detected")
    if notice.count():  # viser's warning about software WebGL: true here, and not what the picture is about
        notice.get_by_role("button").click()
        expect(notice).to_have_count(0)
    tab.mouse.move(0, VIEWPORT_H - 1)  # no hover highlight on the GUI
    png = shot(tab, "viewer")
    assert not is_blank(png.read_bytes())
    assert not errors, errors


def test_the_viewer_refuses_a_browser_without_its_cookie(browser, live_server) -> None:
    context = browser.new_context(base_url=live_server.url)
    try:
        anon = context.new_page()
        for path in ("/viewer/", "/viewer/episode/1/", "/viewer/?episode=1"):
            r = anon.goto(path)
            assert r is not None and r.status == 401, (path, r and r.status)
            assert "open the viewer from the episode page" in r.json()["error"]["message"]
        forged = anon.goto("/viewer/?ticket=t.9999999999.1.00.forged&episode=1")
        assert forged is not None and forged.status == 401
        assert not [c for c in context.cookies() if c["name"] == "casog_viewer"]
        ws = live_server.url.replace("http://", "ws://", 1) + "/viewer/"
        # from a page of the service (the 401 above runs nothing and may connect nowhere: default-src 'none')
        anon.goto("/ui/signin.html")
        got = anon.evaluate("""url => new Promise(done => {
            const ws = new WebSocket(url);
            ws.onopen = () => { ws.close(); done("open"); };
            ws.onclose = () => done("refused");
        })""", ws)
        assert got == "refused"
    finally:
        context.close()
