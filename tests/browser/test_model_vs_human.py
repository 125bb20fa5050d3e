"""Model vs human on the episode page (issue 11, item 1), in the browser against the real server: a model's
greedy action beside the recorded one on the action chart, its π at the current step, the agreement and the
disagreeing steps (marked on every chart, listed as links); for an autonomous delivery the served
probabilities and the safety events; and the episode list sorted by disagreement (item 3)."""

from __future__ import annotations

import json
import uuid
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect
from sqlalchemy import update

from backend import models
from backend.services import registry
from tests.backend.fakes import add_model, make_episode, npz_bytes

ONE_HOT = [[0.91 if a == k else 0.01 for a in range(10)] for k in range(10)]


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def upload(live_server, tag: str, episodes: dict[str, list[int]]) -> tuple[int, list[int]]:
    """One demonstration session holding episodes {name: actions}; → (session id, episode ids)."""
    files = [("files", (f"{name}.npz", npz_bytes(make_episode(actions, operator=f"mvh-{tag}", seed=i, name=name)),
                        "application/octet-stream")) for i, (name, actions) in enumerate(episodes.items())]
    r = live_server.api("POST", "/sessions", data={"metadata": json.dumps({})}, files=files)
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["episode_ids"]


def test_episode_page_shows_the_model_beside_the_recorded_actions(signed_in_page: Page, live_server, shot) -> None:
    page, rt = signed_in_page, live_server.runtime
    tag = uuid.uuid4().hex[:8]
    # recorded 0 0 5 0 1; the model's greedy 0 0 0 0 1: agreement 4/5, they differ at t = 2, where the
    # endpoint sent the retract (5) on a safety event
    session_id, (eid, other) = upload(live_server, tag, {f"mvh-{tag}": [0, 0, 5, 0, 1], f"mvh-{tag}-b": [0, 1]})
    mid = add_model(rt, f"mvh-{tag}")
    sid = str(uuid.uuid4())
    with rt.sessions() as db:
        registry.store_policy_actions(db, mid, {
            f"{eid:06d}-x.npz": {"greedy": [0, 0, 0, 0, 1], "probs": [ONE_HOT[0]] * 2 + [
                [0.6, 0.0, 0.0, 0.0, 0.0, 0.4, 0.0, 0.0, 0.0, 0.0]] + [ONE_HOT[0], ONE_HOT[1]]},
            f"{other:06d}-y.npz": {"greedy": [0, 1], "probs": [ONE_HOT[0], ONE_HOT[1]]}})
        registry.store_td_errors(db, mid, {f"{eid:06d}-x.npz": [0.1, 0.2, 0.9, 0.1, 0.1]})
        # the policy session that served it (as the endpoint records it; the masks are not read here)
        db.add(models.PolicySession(id=sid, phantom_id="default", status="closed", outcome="success", n_steps=6,
                                    episode_id=eid))
        db.flush()
        db.add_all([models.PolicyStep(session_id=sid, t=t, model_id=mid, action=a, probs=ONE_HOT[a if t != 2 else 0],
                                      torque=0.9 if t == 2 else 0.1, safety=t == 2, height=140, width=140,
                                      vessel_packed=b"", wire_packed=b"", server_ms=3.0)
                    for t, a in enumerate([0, 0, 5, 0, 1, 0])])
        ep = db.get(models.Episode, eid)
        db.execute(update(models.Episode).where(models.Episode.id == eid)
                   .values(meta={**ep.meta, "policy_session": sid}))
        db.commit()

    page.goto(f"/ui/episode.html?id={eid}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.get_by_label("Compare with")).to_have_value(str(mid))
    agreement = page.locator("#agreement")
    expect(agreement).to_be_visible()
    expect(agreement).to_have_attribute("data-disagree", "2")
    expect(agreement).to_contain_text(f"mvh-{tag}:v1 (mvh-{tag}) agrees with the recorded action at 80.0 % of the "
                                      "steps (4 of 5); its greedy action differs at ▼ t = 2.")
    for chart in ("action", "pi", "reward", "torque", "td"):  # the disagreeing step and the safety event, everywhere
        expect(page.locator(f'[data-chart="{chart}"] .mark.disagree')).to_have_count(1)
        expect(page.locator(f'[data-chart="{chart}"] .mark.disagree')).to_have_attribute("data-x", "2")
        expect(page.locator(f'[data-chart="{chart}"] .mark.safety')).to_have_attribute("data-x", "2")
    expect(page.locator(f'[data-chart="action"] path[data-series="mvh-{tag}:v1 greedy"]')).to_have_count(1)
    expect(page.locator("#served-summary")).to_contain_text("safety events at t = 2")

    agreement.get_by_role("button", name="2").click()  # the listed step is a link to it
    expect(page.locator("#step-label")).to_have_attribute("data-t", "2")
    greedy = page.locator("#greedy-at-t")
    expect(greedy).to_have_attribute("data-agrees", "false")
    expect(greedy).to_contain_text("≠ recorded")
    rows = page.locator("#pi-at-t .pi-row")  # π of the model and the served probabilities, per action
    expect(rows).to_have_count(10)
    expect(rows.nth(0).locator("td").nth(1)).to_have_attribute("data-p", "0.600")
    expect(rows.nth(5).locator("td").nth(1)).to_have_attribute("data-p", "0.400")
    expect(rows.nth(0).locator("td").nth(2)).to_have_attribute("data-p", "0.910")
    expect(rows.nth(5)).to_contain_text("◀ recorded")
    expect(page.locator("#pi-at-t caption")).to_contain_text("would take forward (not the recorded action)")
    expect(page.locator("#pi-at-t caption")).to_contain_text("safety event: retract sent")
    expect(page.locator("#served-at-t")).to_have_attribute("data-safety", "true")
    shot(page, "episode-model-vs-human")

    page.keyboard.press("ArrowRight")  # a step where they agree
    expect(page.locator("#greedy-at-t")).to_have_attribute("data-agrees", "true")

    page.get_by_label("Compare with").select_option("")  # no model: no marks but the safety event's
    expect(agreement).to_be_hidden()
    expect(page.locator('[data-chart="action"] .mark.disagree')).to_have_count(0)
    expect(page.locator('[data-chart="action"] .mark.safety')).to_have_count(1)

    # the episode list sorted by disagreement with that model: the server's order, and the agreement shown
    page.goto(f"/ui/episodes.html?session_id={session_id}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    page.get_by_label("Sort by").select_option("disagreement")
    page.get_by_label("TD errors of").select_option(str(mid))
    page.get_by_label("Order").select_option("desc")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#episodes tbody tr").first).to_have_attribute("data-episode-id", str(eid))
    expect(page.locator("#episodes tbody tr")).to_have_count(2)
    expect(page.locator("#episodes tbody tr td.agree")).to_have_text(["80 %", "100 %"])
    assert "sort=disagreement" in page.url
