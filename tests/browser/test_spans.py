"""Span annotations on the episode page (issue 11, item 2): drag across a chart to select steps, label
them, see the span listed and shaded on every chart, and delete it — against the real server."""

from __future__ import annotations

import re
import uuid
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def test_select_a_span_on_a_chart_label_it_and_see_it_listed(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    r = live_server.api("GET", "/episodes", params={"operator": "V2", "min_length": 12, "limit": 1})
    assert r.status_code == 200, r.text
    ep = r.json()["items"][0]
    label = f"tip-lost-{uuid.uuid4().hex[:6]}"
    page.goto(f"/ui/episode.html?id={ep['id']}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("#span-list")).to_contain_text("no spans yet")

    # drag across the reward chart from about 30 % to 60 % of its plot
    chart = page.locator('[data-chart="reward"] svg.chart')
    box = chart.bounding_box()
    assert box is not None
    y = box["y"] + box["height"] / 2
    page.mouse.move(box["x"] + box["width"] * 0.3, y)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.45, y, steps=4)
    page.mouse.move(box["x"] + box["width"] * 0.6, y, steps=4)
    page.mouse.up()
    form = page.locator("#span-form")
    expect(form).to_have_attribute("data-selection", re.compile(r"^\d+-\d+$"))
    t_start, t_end = (int(v) for v in form.get_attribute("data-selection").split("-"))
    assert 0 < t_start < t_end < ep["length"], (t_start, t_end)
    expect(page.get_by_label("From step")).to_have_value(str(t_start))
    expect(page.get_by_label("To step")).to_have_value(str(t_end))
    expect(page.locator("#step-label")).to_have_text(f"t = 0 of {ep['length']}")  # a drag is no click: t stays
    expect(page.locator("#charts .band.pending")).to_have_count(4)  # the selection is shaded on every chart

    page.get_by_label("Label", exact=True).fill(label)
    page.get_by_label("Span note").fill("tip behind the catheter")
    page.get_by_role("button", name="Add span").click()
    expect(page.get_by_role("status")).to_contain_text("added")
    item = page.locator(f'#span-list li[data-label="{label}"]')
    expect(item).to_contain_text(f"{label} {t_start}–{t_end}")
    expect(item).to_contain_text("tip behind the catheter")
    expect(item).to_contain_text("admin")  # the author: the admin token's name
    expect(page.locator(f'#charts .band[data-label="{label}"]')).to_have_count(4)
    expect(page.locator("#charts .band.pending")).to_have_count(0)
    stored = live_server.api("GET", f"/episodes/{ep['id']}/spans").json()
    assert [(s["t_start"], s["t_end"], s["label"]) for s in stored] == [(t_start, t_end, label)]
    shot(page, "episode-spans")

    page.reload()  # listed and shaded from the server's answer too
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator(f'#charts .band[data-label="{label}"]')).to_have_count(4)
    page.get_by_role("button", name=f"Delete span {label}").click()
    expect(page.locator(f'#span-list li[data-label="{label}"]')).to_have_count(0)
    expect(page.locator(f'#charts .band[data-label="{label}"]')).to_have_count(0)
    assert live_server.api("GET", f"/episodes/{ep['id']}/spans").json() == []
