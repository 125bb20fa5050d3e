"""The pages work without a mouse: sign in, filter the episodes, open one and step through it, using only
Tab, typing, arrow keys and Enter — each control reached in the page's tab order."""

from __future__ import annotations

import re

from playwright.sync_api import Page, expect

from tests.browser.test_pages import api_json, goto


def tab_to(page: Page, selector: str, limit: int = 60) -> None:
    """Press Tab until the focused element matches ``selector`` (fails if it is not in the tab order)."""
    for _ in range(limit):
        if page.evaluate("s => document.activeElement && document.activeElement.matches(s)", selector):
            return
        page.keyboard.press("Tab")
    raise AssertionError(f"{selector} was not reached with Tab in {limit} presses")


def test_sign_in_filter_and_review_an_episode_with_the_keyboard_only(page: Page, live_server) -> None:
    goto(page, "/ui/signin.html")
    tab_to(page, "input#token")
    page.keyboard.type(live_server.token)
    page.keyboard.press("Enter")
    expect(page.locator("#who-name")).to_have_text("admin")
    tab_to(page, "a#continue")
    page.keyboard.press("Enter")
    expect(page).to_have_url(re.compile(r"/ui/episodes\.html"))
    page.locator("html[data-ready=true]").wait_for(state="attached")

    tab_to(page, "#f-operator")
    v2_index = page.locator("#f-operator option").all_inner_texts().index("V2")
    for _ in range(v2_index):  # a closed <select> takes arrow keys
        page.keyboard.press("ArrowDown")
    expect(page.locator("#f-operator")).to_have_value("V2")
    page.keyboard.press("Enter")
    v2 = api_json(live_server, "GET", "/episodes", params={"operator": "V2", "limit": 1000})
    expect(page.locator("#episode-total")).to_have_attribute("data-total", str(v2["total"]))

    first = v2["items"][0]["id"]
    tab_to(page, f"#episodes a[href*='episode.html?id={first}']")
    page.keyboard.press("Enter")
    expect(page).to_have_url(re.compile(rf"/ui/episode\.html\?id={first}\b"))
    page.locator("html[data-ready=true]").wait_for(state="attached")
    label = page.get_by_text(re.compile(r"^t = \d+ of \d+$"))
    expect(label).to_have_text(re.compile(r"^t = 0 of "))
    tab_to(page, "input[type=range]")
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    expect(label).to_have_text(re.compile(r"^t = 2 of "))
    # focus is always visible: the focused control draws an outline
    outline = page.evaluate("getComputedStyle(document.activeElement).outlineStyle")
    assert outline not in ("none", ""), outline
