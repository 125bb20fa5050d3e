"""Demonstrate here in real headless Chromium: the phantom's regions and states ranked by a model's TD errors,
and a "Demonstrate here" button that opens teleoperation at the state; the saved demonstration keeps it."""

from __future__ import annotations

import uuid

from playwright.sync_api import expect

from backend import models
from backend.services import registry

ACTIONS = [0, 0, 1, 0, 2, 0, 0, 3, 0, 5, 0, 0]  # stays inside the model from seed 7


def test_demonstrate_here_starts_teleoperation_at_a_ranked_state(signed_in_page, live_server, shot) -> None:
    page = signed_in_page
    tag = uuid.uuid4().hex[:8]
    # two simulator deliveries of our own (the shared server's demonstrations stay without TD errors)
    ids = []
    for seed in (7, 8):
        r = live_server.api("POST", "/teleop/save", json={"phantom_id": "default", "seed": seed, "actions": ACTIONS,
                                                          "notes": f"demonstrate-{tag}"})
        assert r.status_code == 201, r.text
        ids.append(r.json()["episode_id"])
    a, b = ids
    rt = live_server.runtime
    with rt.sessions() as db:  # a model whose TD errors the worker stored: largest at step 5 of a
        row = models.Model(name=f"demo-{tag}", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                           config_blob="1" * 64, config={}, metrics={})
        db.add(row)
        db.commit()
        model_id = row.id
        da = [0.2] * len(ACTIONS)
        da[5] = -4.0
        registry.store_td_errors(db, model_id, {f"{a:06d}-a.npz": da, f"{b:06d}-b.npz": [1.0] * len(ACTIONS)})

    del page.casog_errors[:]
    page.goto(f"/ui/demonstrate.html?model_id={model_id}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("#map")).to_have_attribute("data-drawn", f"{model_id}:default:10")
    expect(page.locator("#model option:checked")).to_contain_text(f"demo-{tag} v1")
    first = page.locator("#states tbody tr").first
    expect(first).to_have_attribute("data-episode-id", str(a))
    expect(first).to_have_attribute("data-t", "5")
    expect(first.locator("td").nth(3)).to_have_text("4.000")
    assert page.locator("#states tbody tr").count() == 2  # one state per episode by default
    expect(page.locator("#regions tbody tr").first.locator("td").nth(2)).not_to_have_text("—")
    assert int(page.locator("#map").get_attribute("data-regions")) > 10
    # the map colours something: the canvas is not one flat colour
    distinct = page.evaluate("""() => { const c = document.getElementById('map');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; const s = new Set();
        for (let i = 0; i < d.length; i += 4 * 97) s.add(d[i] << 16 | d[i + 1] << 8 | d[i + 2]); return s.size; }""")
    assert distinct > 3
    shot(page, "demonstrate")

    link = first.get_by_role("link", name="Demonstrate here")
    assert f"start_episode={a}" in link.get_attribute("href") and "start_t=5" in link.get_attribute("href")
    link.click()
    page.locator("body[data-ready='true']").wait_for()
    expect(page.locator("#start-box")).to_be_visible()
    expect(page.locator("#start-text")).to_contain_text(f"step 5 of episode {a}")
    expect(page.locator("#step")).to_have_text("0")
    expect(page.locator("#seed")).to_be_disabled()
    expect(page.locator("#seed")).to_have_value("7")
    # the simulator is where the stored delivery was at step 5: the frame the server replays there
    ref = live_server.api("POST", "/teleop/step", json={"phantom_id": "default", "seed": 7,
                                                        "actions": ACTIONS[:5]}).json()
    expect(page.locator("#frame")).to_have_attribute("src", ref["frame"])
    page.keyboard.press("ArrowUp")
    expect(page.locator("#step")).to_have_text("1")
    page.keyboard.press("ArrowUp")
    expect(page.locator("#step")).to_have_text("2")
    page.get_by_role("button", name="Save").click()
    expect(page.locator("#saved")).to_contain_text(f"from step 5 of episode {a}")
    demo = int(page.locator("#saved").get_attribute("data-episode-id"))
    ep = live_server.api("GET", f"/episodes/{demo}").json()
    assert (ep["start_episode_id"], ep["start_t"], ep["length"]) == (a, 5, 2)
    shot(page, "demonstrate-teleop")

    # its episode page says where it started, with a link to that episode
    page.goto(f"/ui/episode.html?id={demo}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("#info-start")).to_have_text(f"step 5 of episode #{a}")
    expect(page.locator("#info-start a")).to_have_attribute("href", f"episode.html?id={a}")

    # back on the ranking, the state counts the demonstration now
    page.goto(f"/ui/demonstrate.html?model_id={model_id}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("#states tbody tr").first.locator("td").nth(6)).to_have_text("1")
    assert page.casog_errors == []
