"""The replay viewer: its thin interface (``backend.viewer.data``) on hand-made values and on stored episodes,
the ``/viewer/`` proxy's protection, and one protocol-level smoke test against a running viser server —
directly and through the service's proxy."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from urllib.parse import parse_qsl

import numpy as np
import pytest

from backend.runtime import Runtime
from backend.services import registry
from backend.viewer import data, paths, proxy, tickets
from tests.backend.conftest import make_settings
from tests.backend.fakes import add_model, make_episode, upload

ADMIN = "viewer-admin-token-" + "x" * 24

# ---- the thin interface on hand-made values -----------------------------------------------------------


def test_colormap_values_are_pinned() -> None:
    got = data.colormap(np.array([0.0, 0.125, 0.5, 1.0, np.nan, -1.0, 2.0]))
    assert got.tolist() == [[68, 1, 84], [64, 42, 112], [33, 145, 140], [253, 231, 37], [128, 128, 128],
                            [68, 1, 84], [253, 231, 37]]
    # |δ| / vmax: the sign of a TD error does not change its colour; missing is grey
    assert data.td_colors(np.array([0.5, -1.0, np.nan]), vmax=2.0).tolist() == [[59, 82, 139], [33, 145, 140],
                                                                                 [128, 128, 128]]
    assert data.td_scale(np.array([np.nan])) == 1.0 and data.td_scale(np.zeros(3)) == 1.0
    assert data.td_scale(np.r_[np.arange(1.0, 101.0), np.nan], q=50) == pytest.approx(50.5)


def test_binning_tips_into_known_cells() -> None:
    tips = np.array([[1, 1], [4, 4], [19, 9], [12.5, 7], [-1, 0], [20, 0], [7, 2]], dtype=float)
    vals = np.array([1.0, 3.0, 5.0, 2.0, 100.0, 100.0, np.nan])  # outside the image / NaN: left out
    h = data.bin_mean(tips, vals, shape=(10, 20), cell=5)
    assert h.count.tolist() == [[2, 0, 0, 0], [0, 0, 1, 1]]
    assert h.mean[0, 0] == 2.0 and h.mean[1, 2] == 2.0 and h.mean[1, 3] == 5.0
    assert np.isnan(h.mean[0, 1]) and np.isnan(h.mean[1, 0])
    centres, means = h.cells()
    assert centres.tolist() == [[2.5, 2.5], [12.5, 7.5], [17.5, 7.5]] and means.tolist() == [2.0, 2.0, 5.0]
    empty = data.bin_mean(np.zeros((0, 2)), np.zeros(0), (7, 7), 5)
    assert empty.count.shape == (2, 2) and not empty.count.any()


def test_playback_arithmetic() -> None:
    # speed 1 = the robot's pace, one step per STEP_S = 0.5 s
    assert data.advance(0.0, 1.0, 0.5, last=10, loop=False) == (1.0, True)
    assert data.advance(3.0, 4.0, 0.25, last=10, loop=False) == (5.0, True)
    assert data.advance(9.5, 1.0, 0.5, last=10, loop=False) == (10.0, False)  # stops on the last step
    assert data.advance(10.0, 1.0, 0.25, last=10, loop=True) == (10.5, True)  # the last step shows too
    assert data.advance(10.5, 1.0, 0.5, last=10, loop=True) == (0.5, True)  # ... then wraps to 0
    assert data.advance(4.0, 1.0, 0.5, last=0, loop=True) == (0.0, False)
    assert [data.step_of(p, 10) for p in (-0.2, 0.0, 3.99, 10.7)] == [0, 0, 3, 10]


def test_side_by_side_layout_and_world_coordinates() -> None:
    assert data.side_by_side_offsets(1, 140) == [(0.0, 0.0)]
    assert data.side_by_side_offsets(3, 140, gap_px=20) == [(0.0, 0.0), (160.0, 0.0), (320.0, 0.0)]
    w = data.to_world(np.array([[0, 0], [10, 140]]), shape=(140, 140), offset=(160.0, 0.0), z=0.5)
    np.testing.assert_allclose(w, [[1.6, 1.4, 0.5], [1.7, 0.0, 0.5]], atol=1e-6)  # y up: the top is high


def test_chart_values_hold_instead_of_nan() -> None:
    np.testing.assert_array_equal(data.plot_values(np.array([np.nan, 1.0, np.nan, 3.0]), 6), [1, 1, 1, 3, 3, 3])
    np.testing.assert_array_equal(data.plot_values(np.full(3, np.nan), 3), [0, 0, 0])
    np.testing.assert_array_equal(data.plot_values(np.array([2.0, 5.0, 7.0]), 2), [2, 5])


def test_step_table_marks_where_the_models_greedy_action_differs() -> None:
    from backend.viewer.charts import step_table
    from backend.viewer.scene import Shown

    def ep(eid: int, action: list[float], greedy: list[float] | None) -> data.EpisodeData:
        n = len(action)
        return data.EpisodeData(eid, f"e{eid}", "vol-1", "success", "demonstration", "p", (10, 10),
                                tip=np.zeros((n, 2)), action=np.array(action),
                                reward=np.array([1.0] * (n - 1) + [np.nan]), torque=np.full(n, 0.25),
                                td_error=np.full(n, np.nan), wire=(np.zeros((0, 2)),) * n,
                                greedy=None if greedy is None else np.array(greedy))

    a = Shown(ep(1, [0, 5, np.nan], [0, 0, np.nan]), "a", (0.0, 0.0))  # T = 2: the model differs at t = 1
    b = Shown(ep(2, [1, np.nan], None), "b", (0.0, 0.0))  # T = 1, no greedy actions stored
    rows = step_table([a, b], 1).splitlines()
    assert rows[0] == "| | step | action | model's greedy |"
    assert rows[2] == "| A | 1/2 | backward | forward ≠ |"
    assert rows[3] == "| B | 1/1 | — | — |"
    assert rows[5:] == ["| | reward | torque | TD |", "|---|---|---|---|", "| A | 1 | 0.25 | — |", "| B | — | 0.25 | — |"]
    assert step_table([a], 0).splitlines()[2] == "| A | 0/2 | forward | forward |"
    assert step_table([a, b], 2).splitlines()[3].startswith("| B | 1/1 |")  # B holds its last step
    assert step_table([], 0) == "No episode chosen."


def test_preselection_path_round_trip() -> None:
    assert paths.preselect_path({"episode": 3, "model": 1, "compare": None}) == "episode/3/model/1/"
    assert paths.parse_preselect_path("episode/3/model/1/") == {"episode": 3, "model": 1}
    assert paths.parse_preselect_path("") == {}
    for bad in ("episode/x", "episode", "style.css", "episode/1/episode/2", "other/1"):
        assert paths.parse_preselect_path(bad) is None, bad
    # the websocket's query, as the proxy writes it upstream and the viewer reads it back
    assert paths.upstream_query({}) == ""
    query = paths.upstream_query({"episode": 3, "compare": 4})
    assert query == "?episode=3&compare=4"
    assert paths.query_preselect(dict(parse_qsl(query[1:]))) == {"episode": 3, "compare": 4}
    assert paths.query_preselect({"episode": "3", "model": "x", "other": "1"}) == {"episode": 3}
    assert paths.link("T", 3, None, 4) == "/viewer/?ticket=T&episode=3&compare=4"


def test_signed_values() -> None:
    key, other = b"k" * 32, b"o" * 32
    t = tickets.sign(key, tickets.TICKET, 7, ttl_s=60, now=1000.0)
    assert tickets.verify(key, t, tickets.TICKET, now=1059.0) == tickets.Grant(7, 1060)
    assert tickets.verify(key, t, tickets.TICKET, now=1060.0) is None  # expired
    assert tickets.verify(key, t, tickets.SESSION, now=1000.0) is None  # a ticket is not a cookie
    assert tickets.verify(other, t, tickets.TICKET, now=1000.0) is None  # another key
    kind, exp, tok, nonce, mac = t.split(".")
    assert tickets.verify(key, ".".join([kind, exp, "1", nonce, mac]), tickets.TICKET, now=1000.0) is None  # forged
    assert tickets.verify(key, "garbage", tickets.TICKET) is None
    cookie = tickets.sign(key, tickets.SESSION, None, 60, now=0)
    assert tickets.verify(key, cookie, tickets.SESSION, now=1).token_id is None


# ---- on stored episodes (SQLite and PostgreSQL) -------------------------------------------------------


def store_td(rt: Runtime, model_id: int, per_episode: dict[int, list[float]]) -> None:
    with rt.sessions() as db:
        registry.store_td_errors(db, model_id, {f"{eid:06d}-ep.npz": v for eid, v in per_episode.items()})


@pytest.fixture
def stored(client, runtime: Runtime) -> dict:
    """Two episodes of the default phantom, a model with TD errors on both, one model without any."""
    eps = [make_episode([0, 5, 5, 1, 3], operator="A", seed=1, name="a1"),
           make_episode([2, 2, 0], operator="B", seed=2, name="b1")]
    ids = upload(client, eps[:1])["episode_ids"] + upload(client, eps[1:])["episode_ids"]
    m, bare = add_model(runtime), add_model(runtime, "bc")
    td = {ids[0]: [0.1, -0.4, 0.2, 0.8, 1.6], ids[1]: [0.3, 0.5, 0.7]}
    store_td(runtime, m, td)
    return {"ids": ids, "episodes": eps, "model": m, "bare": bare, "td": td}


def test_episode_rows_td_and_wire(runtime: Runtime, stored: dict) -> None:
    a_id, ep = stored["ids"][0], stored["episodes"][0]
    with runtime.sessions() as db:
        got = data.load_episode(db, runtime.blobs, a_id, stored["model"])
        without = data.load_episode(db, runtime.blobs, a_id, stored["bare"])
        choices = data.episode_choices(db)
        assert data.model_choices(db) == [(stored["model"], "casog:v1"), (stored["bare"], "bc:v1")]
        assert data.default_model(db) == stored["bare"]  # nothing deployed: the newest
    assert (got.length, got.operator, got.outcome, got.phantom_id, got.shape) == (5, "A", "success", "default",
                                                                                  (140, 140))
    assert got.label == f"#{a_id} A · success · 5 steps" and (a_id, got.label) in choices
    np.testing.assert_allclose(got.td_error[:5], stored["td"][a_id])
    assert np.isnan(got.td_error[5])  # no TD error at the final observation
    assert np.isnan(without.td_error).all()
    np.testing.assert_allclose(got.action[:5], [0, 5, 5, 1, 3])
    assert np.isnan(got.action[5]) and np.isnan(got.reward[5])
    np.testing.assert_allclose(got.tip, ep.tip, rtol=1e-6)
    np.testing.assert_allclose(got.torque, ep.torque, rtol=1e-6)
    assert len(got.wire) == 6
    for t in (0, 3, 5):
        ys, xs = np.nonzero(ep.wire[t])
        assert sorted(map(tuple, got.wire[t].tolist())) == sorted(zip(xs.tolist(), ys.tolist(), strict=True))
    # the trajectory's colours: grey where the model has no TD error
    cols = data.td_colors(got.td_error, vmax=1.6)
    assert cols[4].tolist() == [253, 231, 37] and cols[5].tolist() == [128, 128, 128]


def test_dataset_wide_heatmap_matches_a_hand_count(runtime: Runtime, stored: dict) -> None:
    with runtime.sessions() as db:
        ph = data.load_phantom(db, runtime.blobs, "default")
        heat = data.td_heatmap(db, stored["model"], "default", ph.shape, cell=10)
        assert not data.td_heatmap(db, stored["bare"], "default", ph.shape, cell=10).count.any()
    assert len(ph.vessel) > 0 and ph.centerline.shape[1:] == (2, 2)
    sums: dict[tuple[int, int], list[float]] = {}
    for eid, ep in zip(stored["ids"], stored["episodes"], strict=True):
        for t, v in enumerate(stored["td"][eid]):
            x, y = (float(c) for c in ep.tip[t])
            if 0 <= x < 140 and 0 <= y < 140:
                sums.setdefault((int(y // 10), int(x // 10)), []).append(v)
    assert int(heat.count.sum()) == sum(len(v) for v in sums.values()) == 8
    for (r, c), vs in sums.items():
        assert heat.count[r, c] == len(vs) and heat.mean[r, c] == pytest.approx(sum(vs) / len(vs))


# ---- the proxy's protection ---------------------------------------------------------------------------


@pytest.fixture
def auth_client(db_url: str, tmp_path: Path):
    """A service requiring tokens; the viewer upstream is a closed port (nothing behind the door)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from tests.backend.test_cli import free_port

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN,
                               viewer_upstream=f"http://127.0.0.1:{free_port()}"))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            yield c, rt
    finally:
        rt.close()


def bearer(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def test_viewer_needs_a_ticket_or_cookie(auth_client) -> None:
    from starlette.testclient import WebSocketDenialResponse
    from starlette.websockets import WebSocketDisconnect

    c, rt = auth_client
    ids = upload_as_admin(c)
    r = c.post("/api/v1/tokens", json={"name": "reader", "scopes": ["read"]}, headers=bearer(ADMIN))
    reader, reader_id = r.json()["token"], r.json()["id"]
    robot = c.post("/api/v1/tokens", json={"name": "robot", "scopes": ["robot"]}, headers=bearer(ADMIN)).json()["token"]

    assert c.get("/api/v1/viewer/link", params={"episode_id": ids[0]}).status_code == 401
    assert c.get("/api/v1/viewer/link", params={"episode_id": ids[0]}, headers=bearer(robot)).status_code == 403
    assert c.get("/api/v1/viewer/link", params={"episode_id": 999999}, headers=bearer(reader)).status_code == 404

    # no ticket, a forged one, an expired one, a cookie value used as a ticket: 401, no cookie
    key = tickets.secret_key(rt.settings)
    forged = tickets.sign(b"not the key" * 3, tickets.TICKET, reader_id, 60)
    expired = tickets.sign(key, tickets.TICKET, reader_id, ttl_s=-1)
    wrong_kind = tickets.sign(key, tickets.SESSION, reader_id, 60)
    for params in ({}, {"ticket": forged}, {"ticket": expired}, {"ticket": wrong_kind}, {"ticket": "x"}):
        r = c.get("/viewer/", params=params, follow_redirects=False)
        assert r.status_code == 401, params
        assert r.json()["error"]["code"] == "unauthorized" and proxy.COOKIE not in c.cookies
    c.cookies.set(proxy.COOKIE, tickets.sign(b"not the key" * 3, tickets.SESSION, reader_id, 60), path="/viewer")
    assert c.get("/viewer/").status_code == 401
    c.cookies.clear()
    with pytest.raises(WebSocketDenialResponse) as denied:
        with c.websocket_connect("/viewer"):
            pass
    assert denied.value.status_code == 401

    # a valid ticket: cookie set (HttpOnly, SameSite=Strict, path /viewer), redirected without the ticket
    link = c.get("/api/v1/viewer/link", params={"episode_id": ids[0]}, headers=bearer(reader))
    assert link.status_code == 200, link.text
    url = link.json()["url"]
    assert url.startswith("/viewer/?ticket=") and f"episode={ids[0]}" in url
    r = c.get(url, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == f"/viewer/episode/{ids[0]}/"
    set_cookie = r.headers["set-cookie"].lower()
    assert "httponly" in set_cookie and "samesite=strict" in set_cookie and "path=/viewer" in set_cookie
    assert proxy.COOKIE in c.cookies
    r = c.get(r.headers["location"])
    assert r.status_code == 502 and r.json()["error"]["code"] == "viewer_unavailable"  # let in; nothing behind
    # another site's page riding the cookie: the Origin guard (backend/security.py) closes the handshake
    # with 1008 (policy violation) before the proxy sees it
    with pytest.raises(WebSocketDisconnect) as denied:
        with c.websocket_connect("/viewer", headers={"origin": "http://evil.example"}):
            pass
    assert denied.value.code == 1008

    # the cookie dies with its token
    assert c.delete(f"/api/v1/tokens/{reader_id}", headers=bearer(ADMIN)).status_code in (200, 204)
    assert c.get(f"/viewer/episode/{ids[0]}/").status_code == 401


def upload_as_admin(c) -> list[int]:
    import json

    from tests.backend.fakes import npz_bytes

    ep = make_episode([0, 5, 1], operator="A", seed=3)
    r = c.post("/api/v1/sessions", data={"metadata": json.dumps({})},
               files=[("files", ("e.npz", npz_bytes(ep), "application/octet-stream"))], headers=bearer(ADMIN))
    assert r.status_code in (200, 201), r.text
    return r.json()["episode_ids"]


# ---- protocol-level smoke test ------------------------------------------------------------------------


def decode_frame(frame: bytes) -> list[dict]:
    """One viser websocket frame: [u64 size][u64 compressed size][zstd(msgpack {messages, ...})][buffers]."""
    import msgspec
    import zstandard

    size, csize = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + csize], max_output_size=size)
    return msgspec.msgpack.decode(inner)["messages"]


HELLO = __import__("msgspec").msgpack.encode({
    "type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 3.0), "fov": 1.0,
    "near": 0.01, "far": 100.0, "image_height": 600, "image_width": 800, "look_at": (0.0, 0.0, 0.0),
    "up_direction": (0.0, 0.0, 1.0)})
"""What a browser sends first: its camera (as msgpack, like viser's client)."""


class Tab:
    """A browser tab at the protocol level: viser's websocket, its decoded messages, and what a user sends."""

    def __init__(self, ws) -> None:
        self.ws, self.messages = ws, []

    async def until(self, cond, limit_s: float = 90.0) -> list[dict]:
        """Read until ``cond(messages)`` holds (a generous limit only stops a hung test; the assertions
        after it decide)."""
        end = time.monotonic() + limit_s
        while not cond(self.messages) and time.monotonic() < end:
            try:
                frame = await asyncio.wait_for(self.ws.recv(), timeout=max(0.1, end - time.monotonic()))
            except TimeoutError:
                break
            if isinstance(frame, bytes):
                self.messages.extend(decode_frame(frame))
        return self.messages

    async def set(self, label: str, value) -> None:
        """What the page sends when a user changes an input (or clicks a button: value true)."""
        import msgspec

        uuid = gui(self.messages)[label]["uuid"]
        await self.ws.send(msgspec.msgpack.encode({"type": "GuiUpdateMessage", "uuid": uuid,
                                                   "updates": {"value": value}}))


async def open_tab(url: str, script, headers: dict | None = None):
    import viser
    from websockets.asyncio.client import connect

    async with connect(url, subprotocols=[f"viser-v{viser.__version__}"], additional_headers=headers,
                       max_size=None) as ws:
        await ws.send(HELLO)  # viser calls on_client_connect on the browser's first camera message
        return await script(Tab(ws))


def gui(messages: list[dict]) -> dict[str, dict]:
    """GUI elements by label (charts by title): their props and value, with later updates applied."""
    by_uuid: dict[str, dict] = {}
    for m in messages:
        if isinstance(m.get("props"), dict) and "uuid" in m:
            by_uuid[m["uuid"]] = {**m["props"], "value": m.get("value"), "uuid": m["uuid"]}
        elif m.get("type") == "GuiUpdateMessage" and m["uuid"] in by_uuid:
            by_uuid[m["uuid"]].update(m["updates"])
    return {e.get("label") or e.get("title"): e for e in by_uuid.values() if e.get("label") or e.get("title")}


def scene_nodes(messages: list[dict]) -> set[str]:
    return {m["name"] for m in messages if isinstance(m.get("name"), str) and m["name"].startswith("/")}


WANT_NODES = {"/episode/a/phantom", "/episode/a/centerline", "/episode/a/heatmap", "/episode/a/trajectory",
              "/episode/a/step_0/wire", "/episode/a/step_5/wire", "/episode/a/tip", "/episode/b/phantom",
              "/episode/b/step_3/wire"}
WANT_GUI = {"Episode A", "Episode B (beside A)", "TD model", "Step", "Play", "Speed", "Loop", "TD error",
            "reward", "torque", "action"}


def shown(messages: list[dict]) -> set[str]:
    """Scene nodes whose latest visibility is on."""
    vis: dict[str, bool] = {}
    for m in messages:
        if m.get("type") == "SetSceneNodeVisibilityMessage":
            vis[m["name"]] = m["visible"]
    return {n for n, v in vis.items() if v}


def removed(messages: list[dict]) -> set[str]:
    return {m["name"] for m in messages if m.get("type") == "RemoveSceneNodeMessage"}


def complete(messages: list[dict]) -> bool:
    """Everything drawn, and step 0 shown — the last thing a (re)load does, so input sent after this is
    not overtaken by it."""
    return (WANT_NODES <= scene_nodes(messages) and WANT_GUI <= set(gui(messages))
            and {"/episode/a/step_0/wire", "/episode/b/step_0/wire"} <= shown(messages))


@pytest.mark.parametrize("engine_kind", ["sqlite"])
def test_viser_protocol_directly_and_through_the_proxy(client, runtime: Runtime, stored: dict,
                                                       proxied_viewer) -> None:
    import httpx

    api, viewer = proxied_viewer
    a, b = stored["ids"]
    m = stored["model"]
    with runtime.sessions() as db:
        labels = dict(data.episode_choices(db))

    # directly: the viewer's own port (with the proof the proxy sends; without it the viewer refuses,
    # tests/backend/test_viewer_hardening.py), preselection in the websocket's query
    seen: dict[str, set[str]] = {}

    async def direct_tab(tab: Tab) -> list[dict]:
        await tab.until(complete)
        await tab.set("Step", 2)  # the user drags the slider: step 2's wires are swapped in
        await tab.until(lambda ms: {"/episode/a/step_2/wire", "/episode/b/step_2/wire"} <= shown(ms))
        seen["after step 2"] = shown(tab.messages)
        add_model(runtime, "cql")  # trained since the tab opened
        await tab.set("Refresh lists", True)
        await tab.until(lambda ms: "cql:v1" in gui(ms)["TD model"]["options"])
        await tab.set("Episode B (beside A)", "(none)")  # B goes, A is drawn again
        return await tab.until(lambda ms: {"/episode/b/phantom", "/episode/b/step_3/wire"} <= removed(ms))

    from backend.viewer import identity

    proof = identity.upstream_headers(identity.instance_key(runtime.settings))[1]
    direct = asyncio.run(open_tab(f"ws://127.0.0.1:{viewer.port}/?episode={a}&model={m}&compare={b}", direct_tab,
                                  headers=proof))
    assert WANT_NODES <= scene_nodes(direct), sorted(scene_nodes(direct))
    g = gui(direct)
    assert WANT_GUI <= set(g), sorted(g)
    assert g["Episode A"]["value"] == labels[a] and g["Episode B (beside A)"]["value"] == labels[b]  # preselected
    assert g["TD model"]["value"] == "casog:v1" and g["Step"]["max"] == 5
    assert {"/episode/a/step_2/wire", "/episode/b/step_2/wire"} <= seen["after step 2"]
    assert "/episode/a/step_0/wire" not in seen["after step 2"]
    assert list(g["TD model"]["options"]) == ["(none)", "casog:v1", "bc:v1", "cql:v1"]
    assert {"/episode/b/phantom", "/episode/b/step_3/wire"} <= removed(direct)

    # through the service: the link's ticket gives the cookie, the page comes back, the websocket relays
    with httpx.Client(base_url=f"http://{api}", timeout=60) as http:  # viser's page is 0.8 MB: slow on a busy CPU
        assert http.get("/viewer/").status_code == 200  # authentication off: the proxy refuses no one
        url = http.get("/api/v1/viewer/link", params={"episode_id": b, "model_id": m}).json()["url"]
        r = http.get(url, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == f"/viewer/episode/{b}/model/{m}/"
        page = http.get(r.headers["location"])
        assert page.status_code == 200 and "<title>Viser</title>" in page.text
        cookie = http.cookies[proxy.COOKIE]
    with httpx.Client(base_url=f"http://{api}", cookies={proxy.COOKIE: cookie + "x"}) as http:
        assert http.get("/viewer/").status_code == 401  # a cookie that is sent is checked, auth on or off

    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as refused:  # the same on the websocket, under a real server
        asyncio.run(open_tab(f"ws://{api}/viewer", lambda tab: tab.until(complete),
                             headers={"Cookie": f"{proxy.COOKIE}={cookie}x"}))
    assert refused.value.response.status_code == 401

    want_via = {"/episode/a/heatmap", "/episode/a/trajectory", "/episode/a/step_3/wire"}

    async def via_tab(tab: Tab) -> list[dict]:
        await tab.until(lambda ms: want_via <= scene_nodes(ms) and WANT_GUI <= set(gui(ms))
                        and "/episode/a/step_0/wire" in shown(ms))
        await tab.set("Speed", "8×")
        await tab.set("Play", True)  # plays to the last step (3) and stops there
        return await tab.until(lambda ms: gui(ms)["Step"]["value"] == 3 and gui(ms)["Play"]["label"] == "Play")

    via = asyncio.run(open_tab(f"ws://{api}/viewer/episode/{b}/model/{m}", via_tab,
                               headers={"Cookie": f"{proxy.COOKIE}={cookie}", "Origin": f"http://{api}"}))
    g = gui(via)
    assert WANT_GUI <= set(g), sorted(g)
    assert g["Episode A"]["value"] == labels[b] and g["Episode B (beside A)"]["value"] == "(none)"
    assert want_via <= scene_nodes(via)
    assert not any(n.startswith("/episode/b/") for n in scene_nodes(via))
    assert g["Step"]["value"] == 3 and g["Play"]["label"] == "Play"  # played through, stopped at the end
    marker = next(s for s in g["TD error"]["series"] if s.get("label") == "A at step")
    assert list(marker["points"]["filter"]) == [3]  # the charts mark the step shown
    assert "/episode/a/step_3/wire" in shown(via)
