"""Layout at a common laptop screen (1280×800) in real headless Chromium, measured by geometry (issue #11,
item 8): the datasets table keeps its actions on screen for a dataset of explicit episode ids, an
autonomous episode's UUID name is one line, the teleop page's action chips are never cut at the top, the
replay viewer's label of episode B is not under its GUI panel, and the sessions panel honours the flag
filter of the episode list.
"""

from __future__ import annotations

import io
import re
import tempfile
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from playwright.sync_api import Page, expect
from sqlalchemy import select

from backend import models
from backend.schemas.operators import OperatorCreate
from backend.schemas.sessions import SessionCreate
from backend.services import uploads
from casog.data.episode import load_episode
from tests.browser.conftest import sign_in
from tests.waiting import HANG_BOUND_MS, wait_steady

LAPTOP = {"width": 1280, "height": 800}
SCENE_TIMEOUT_MS = HANG_BOUND_MS  # as test_viewer_page.py: a hang bound (the first websocket message is big)
EPS = 0.5  # px: sub-pixel layout rounding


@pytest.fixture
def laptop(browser, live_server) -> Iterator[Page]:
    """A page at 1280×800, signed in with the admin token (the ``signed_in_page`` steps, another size)."""
    context = browser.new_context(viewport=LAPTOP, base_url=live_server.url)
    context.set_default_timeout(15_000)
    yield sign_in(context.new_page(), live_server.token)
    context.close()


def goto(page: Page, path: str) -> None:
    page.goto(path)
    page.locator("html[data-ready=true]").wait_for(state="attached")


def inside(inner: dict, outer: dict) -> bool:
    return (inner["x"] >= outer["x"] - EPS and inner["y"] >= outer["y"] - EPS
            and inner["x"] + inner["width"] <= outer["x"] + outer["width"] + EPS
            and inner["y"] + inner["height"] <= outer["y"] + outer["height"] + EPS)


def intersect(a: dict, b: dict) -> bool:
    return (a["x"] < b["x"] + b["width"] - EPS and b["x"] < a["x"] + a["width"] - EPS
            and a["y"] < b["y"] + b["height"] - EPS and b["y"] < a["y"] + a["height"] - EPS)


def id_runs(ids: list[int]) -> str:
    runs: list[list[int]] = []
    for i in sorted(ids):
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}–{b}" for a, b in runs)


# ----------------------------------------------------------------------------- datasets
def test_a_dataset_of_episode_ids_keeps_its_actions_on_screen(laptop: Page, live_server) -> None:
    ids = [e["id"] for e in live_server.api("GET", "/episodes", params={"limit": 1000}).json()["items"]]
    assert len(ids) >= 40  # the seeded demonstrations: a long list of ids
    name = f"by-ids-{uuid.uuid4().hex[:6]}"
    r = live_server.api("POST", "/datasets", json={"name": name, "episode_ids": ids})
    assert r.status_code == 201, r.text
    goto(laptop, "/ui/datasets.html")
    row = laptop.locator(f'#datasets tbody tr[data-name="{name}"]')
    expect(row).to_be_visible()

    wrap = laptop.locator("#datasets").locator("xpath=..")  # .table-wrap
    box = wrap.bounding_box()
    screen = {"x": 0, "y": 0, "width": LAPTOP["width"], "height": 10_000}  # across: below the fold is fine
    actions = row.locator("a.button, button, select")
    assert actions.count() == 5  # Train…, the export format, Export, Freeze, Delete
    for i in range(actions.count()):
        b = actions.nth(i).bounding_box()
        assert inside(b, box) and inside(b, screen), (actions.nth(i).inner_text(), b, box)
    assert wrap.evaluate("w => w.scrollWidth <= w.clientWidth"), "the table scrolls sideways"
    # the ids are all still there, as runs, in the cell's title
    cell = row.locator("td.filter")
    expect(cell).to_have_attribute("title", f"episodes {id_runs(ids)}")
    expect(cell).to_contain_text(f"{len(ids)} episodes by id")


# ----------------------------------------------------------------------------- episodes and sessions
def add_autonomous_episode(live_server) -> tuple[int, str]:
    """An autonomous episode as ``policy_sessions.close`` stores one, named ``policy-<UUID>``: a seeded
    demonstration's arrays under a policy session's id (new bytes, so not a duplicate of the demonstration)."""
    rt, s = live_server.runtime, live_server.settings
    with rt.sessions() as db:
        row = db.scalars(select(models.Episode).order_by(models.Episode.id)).first()
        raw, phantom_id = rt.blobs.get(row.blob_key), row.phantom_id
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "demo.npz"
        path.write_bytes(raw)
        ep = load_episode(path)
    sid = str(uuid.uuid4())
    ep.meta = {**ep.meta, "operator_id": "policy-model-none", "policy_session": sid}
    buf = io.BytesIO()
    np.savez_compressed(buf, **ep.to_arrays())
    meta = SessionCreate(operator=OperatorCreate(anon_id="policy-model-none", experience="policy"),
                         phantom_id=phantom_id, notes=f"autonomous delivery, policy session {sid}")
    limits = uploads.Limits(s.max_episode_bytes, s.max_files_per_upload, s.max_upload_bytes)
    with rt.sessions() as db:
        sess, created = uploads.ingest_session(db, rt.blobs, rt.journal, meta,
                                               [uploads.UploadedFile(f"policy-{sid}.npz", buf.getvalue())],
                                               limits, kind="autonomous")
        assert created
        return sess.episodes[0].id, sess.episodes[0].name


def test_an_autonomous_episodes_uuid_name_is_one_line(laptop: Page, live_server) -> None:
    episode_id, name = add_autonomous_episode(live_server)
    assert re.fullmatch(r"policy-[0-9a-f]{8}(-[0-9a-f]{4}){3}-[0-9a-f]{12}", name), name
    goto(laptop, "/ui/episodes.html?kind=autonomous")
    row = laptop.locator(f'#episodes tbody tr[data-episode-id="{episode_id}"]')
    link = row.locator("td").nth(1).get_by_role("link")
    expect(link).to_be_visible()
    line = link.evaluate("a => parseFloat(getComputedStyle(a).lineHeight)")
    assert link.evaluate("a => a.getClientRects().length") == 1  # one line box
    assert link.bounding_box()["height"] <= line + EPS, (link.bounding_box(), line)
    expect(link).to_have_text(f"{name[:len('policy-') + 8]}…")
    expect(link).to_have_attribute("title", name)  # the whole name kept
    expect(link).to_have_accessible_name(name)


def sessions_shown(page: Page) -> list[int]:
    rows = page.locator("#sessions tbody tr[data-session-id]")
    return [int(rows.nth(i).get_attribute("data-session-id")) for i in range(rows.count())]


def test_the_sessions_panel_honours_the_flag_filter(laptop: Page, live_server) -> None:
    page = laptop
    items = live_server.api("GET", "/episodes", params={"limit": 1000}).json()["items"]
    sessions = {e["session_id"] for e in items}
    assert len(sessions) >= 2
    episode = items[-1]  # one episode of one session gets a flag no other episode has
    flag = f"layout-{uuid.uuid4().hex[:6]}"
    r = live_server.api("PATCH", f"/episodes/{episode['id']}", json={"flags": [*episode["flags"], flag]})
    assert r.status_code == 200, r.text
    goto(page, "/ui/episodes.html")
    everything = sessions_shown(page)
    assert set(everything) >= sessions

    page.get_by_label("Flag", exact=True).fill(flag)
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#episode-total")).to_have_attribute("data-total", "1")  # the list: that episode
    expect(page.locator("#sessions tbody tr[data-session-id]")).to_have_count(1)  # the panel: its session
    assert sessions_shown(page) == [episode["session_id"]]
    size = len(live_server.api("GET", f"/sessions/{episode['session_id']}").json()["episode_ids"])
    expect(page.locator("#sessions tbody tr td.num")).to_have_text(f"1 / {size}")  # one of its episodes

    page.get_by_label("Flag", exact=True).fill(f"{flag}-none")  # a flag no episode has: no session either
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#episode-total")).to_have_attribute("data-total", "0")
    expect(page.locator("#sessions tbody")).to_contain_text("No sessions match.")

    page.get_by_label("Flag", exact=True).fill("")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#sessions tbody tr[data-session-id]")).to_have_count(len(everything))


# ----------------------------------------------------------------------------- teleoperation
CUT_CHIPS = """h => { const box = h.getBoundingClientRect();
  return [...h.children].map(li => li.getBoundingClientRect())
    .filter(r => r.bottom > box.top + 0.5 && r.top < box.bottom - 0.5)  // at least partly shown
    .filter(r => r.top < box.top - 0.5 || r.bottom > box.bottom + 0.5).length }"""  # ... but not whole


def test_teleop_action_chips_are_never_cut_at_the_top(laptop: Page) -> None:
    page = laptop
    page.goto("/ui/teleop.html")
    page.locator("body[data-ready='true']").wait_for()
    page.locator("#phantom").select_option("default")
    page.locator("#seed").fill("4242")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#frame")).to_be_visible()
    history = page.locator("#history")
    n = 40  # forward and back: the delivery goes on, and the chips fill more rows than the box shows
    for i in range(n):
        page.keyboard.press("ArrowUp" if i % 2 == 0 else "ArrowDown")
        expect(page.locator("#history li")).to_have_count(i + 1)
    expect(page.locator("#step")).to_have_text(str(n))
    assert history.evaluate("h => h.scrollHeight > h.clientHeight + 24")  # it scrolls: several rows hidden

    # the newest action scrolled into view, the rows above it whole
    last = page.locator("#history li").last.bounding_box()
    assert inside(last, history.bounding_box())
    assert history.evaluate(CUT_CHIPS) == 0
    # the reader scrolls a little: the box comes to rest on a whole row
    at_rest = lambda: (history.evaluate("h => h.scrollTop"), history.evaluate(CUT_CHIPS))  # noqa: E731
    history.evaluate("h => { h.scrollTop = 30; }")
    assert wait_steady("the scrolled history box", at_rest)[1] == 0  # at rest (waited for, not slept): no row cut
    history.evaluate("h => { h.scrollTop = 0; }")
    wait_steady("the history box scrolled back", at_rest)
    first = page.locator("#history li").first.bounding_box()
    assert first["y"] >= history.bounding_box()["y"] - EPS
    assert history.evaluate(CUT_CHIPS) == 0


# ----------------------------------------------------------------------------- replay viewer
# The on-screen box of a viser label. viser draws labels into the WebGL canvas (label/LabelRenderer.tsx),
# not as DOM nodes: project the label's position with the scene's camera (window.__viserMutable, viser's
# own E2E hook) and size it as viser lays it out (label/labelLayout.ts: a 12 CSS px em at an 800 px tall
# viewport in its font stack, 0.2 line heights of padding, placed by its anchor).
LABEL_BOX = """name => {
  const m = window.__viserMutable, node = window.__viserSceneTree?.getState()[name];
  const parent = m?.nodeRefFromName[name.slice(0, name.lastIndexOf("/"))];
  const pose = m?.nodePoseData[name];
  if (!node || !parent || !pose || !m.camera) return null;
  const p = m.camera.position.clone().set(...pose.position).applyMatrix4(parent.matrixWorld).project(m.camera);
  const canvas = document.querySelector("canvas").getBoundingClientRect();
  const x = canvas.left + (p.x + 1) / 2 * canvas.width, y = canvas.top + (1 - p.y) / 2 * canvas.height;
  const ctx = document.createElement("canvas").getContext("2d");
  ctx.font = '12px -apple-system, BlinkMacSystemFont, "Segoe UI", "Roboto", "Helvetica Neue", Arial, sans-serif';
  const t = ctx.measureText(node.message.props.text);
  const line = t.fontBoundingBoxAscent + t.fontBoundingBoxDescent, pad = 0.2 * line;
  const w = t.width + pad, h = line + pad;
  const [v, hz] = node.message.props.anchor.split("-");
  return { x: hz === "left" ? x : hz === "right" ? x - w : x - w / 2,
           y: v === "top" ? y : v === "bottom" ? y - h : y - h / 2, width: w, height: h };
}"""


def test_the_viewers_episode_labels_are_clear_of_its_gui_panel(laptop: Page, live_server) -> None:
    page = laptop
    items = live_server.api("GET", "/episodes", params={"limit": 2}).json()["items"]
    a, b = items[0]["id"], items[1]["id"]
    link = live_server.api("GET", "/viewer/link", params={"episode_id": a, "compare_id": b})
    assert link.status_code == 200, link.text
    page.goto(link.json()["url"])
    expect(page.get_by_label("Episode A")).to_have_value(re.compile(f"^#{a} "), timeout=SCENE_TIMEOUT_MS)
    expect(page.get_by_label("Episode B (beside A)")).to_have_value(re.compile(f"^#{b} "))
    panel = page.locator("[data-testid=floating-panel]")  # viser's control panel (its own test id)
    expect(panel).to_be_visible()
    canvas = page.locator("canvas").first.bounding_box()

    def settled() -> tuple[dict, dict] | None:
        boxes = [page.evaluate(LABEL_BOX, f"/episode/{k}/label") for k in "ab"]
        return None if None in boxes else (boxes[0], boxes[1])

    # drawn, and the camera (framed after the scene) come to rest: two equal reads 0.25 s apart
    label_a, label_b = wait_steady("the episode labels", settled)
    gui = panel.bounding_box()
    for box in (label_a, label_b):
        assert not intersect(box, gui), (box, gui)
        assert inside(box, canvas), (box, canvas)
    assert label_a["x"] + label_a["width"] <= label_b["x"]  # side by side, A left of B
