"""Triage on the episode list (issue 11, item 3): the sort and filter controls ask the server, and the
rows come in the server's order — by a chosen column (from the select or a header), flagged only, by
span label — against the real server."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def api_ids(live_server, **params) -> list[int]:
    r = live_server.api("GET", "/episodes", params={"limit": 20, **params})
    assert r.status_code == 200, r.text
    return [e["id"] for e in r.json()["items"]]


def row_ids(page: Page) -> list[int]:
    return [int(x) for x in page.locator("#episodes tbody tr").evaluate_all("rs => rs.map(r => r.dataset.episodeId)")]


def test_sort_and_filter_the_episode_list_on_the_server(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    page.goto("/ui/episodes.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")

    page.get_by_label("Sort by").select_option("length")
    page.get_by_label("Order").select_option("desc")
    page.get_by_role("button", name="Apply filters").click()
    want = api_ids(live_server, sort="length", order="desc")
    expect(page.locator("#episodes tbody tr").first).to_have_attribute("data-episode-id", str(want[0]))
    assert row_ids(page) == want
    assert "sort=length" in page.url and "order=desc" in page.url
    expect(page.locator('#episodes th[data-sort="length"]')).to_have_attribute("aria-sort", "descending")

    page.locator('#episodes th[data-sort="backward_steps"] button').click()  # a header sorts, largest first
    want = api_ids(live_server, sort="backward_steps", order="desc")
    expect(page.locator("#episodes tbody tr").first).to_have_attribute("data-episode-id", str(want[0]))
    assert row_ids(page) == want
    page.locator('#episodes th[data-sort="backward_steps"] button').click()  # again: reversed
    want = api_ids(live_server, sort="backward_steps", order="asc")
    expect(page.locator('#episodes th[data-sort="backward_steps"]')).to_have_attribute("aria-sort", "ascending")
    expect(page.locator("#episodes tbody tr").first).to_have_attribute("data-episode-id", str(want[0]))
    assert row_ids(page) == want

    # flag one episode and label a span of another: the filters find them
    flagged, labelled = api_ids(live_server, sort="episode_reward", order="desc")[:2]
    tag = f"triage-{uuid.uuid4().hex[:6]}"
    assert live_server.api("PATCH", f"/episodes/{flagged}", json={"flags": [tag]}).status_code == 200
    assert live_server.api("POST", f"/episodes/{labelled}/spans",
                           json={"t_start": 0, "t_end": 1, "label": tag}).status_code == 201
    page.get_by_label("Flagged only").check()
    page.get_by_role("button", name="Apply filters").click()
    want = api_ids(live_server, flagged="true", sort="backward_steps", order="asc")
    expect(page.locator("#episode-total")).to_have_attribute(
        "data-total", str(live_server.api("GET", "/episodes", params={"flagged": "true"}).json()["total"]))
    assert flagged in want and row_ids(page) == want
    page.get_by_label("Flagged only").uncheck()
    page.get_by_label("Span label").fill(tag)
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#episodes tbody tr")).to_have_count(1)
    expect(page.locator("#episodes tbody tr")).to_have_attribute("data-episode-id", str(labelled))
    expect(page.locator("#episodes tbody tr td.flags .span-label")).to_have_text(tag)
    shot(page, "episodes-triage")

    # sorting by TD error needs a model: the page says so before asking the server
    page.get_by_label("Span label").fill("")
    page.get_by_label("Sort by").select_option("td_error")
    page.get_by_label("TD errors of").select_option("")
    page.get_by_role("button", name="Apply filters").click()
    assert page.evaluate("document.getElementById('f-td-model').validationMessage")
    assert "sort=td_error" not in page.url
