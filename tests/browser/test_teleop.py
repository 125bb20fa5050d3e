"""Teleoperation in real headless Chromium: keyboard, an emulated gamepad, and saving a demonstration."""

from __future__ import annotations

from playwright.sync_api import expect

# A stand-in for the browser's Gamepad API: the test moves its sticks through window.__pad.
FAKE_GAMEPAD = """
(() => {
  const button = () => ({ pressed: false, touched: false, value: 0 });
  window.__pad = { axes: [0, 0, 0, 0], r2: false };
  navigator.getGamepads = () => [{
    id: "test pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard", timestamp: Date.now(),
    axes: window.__pad.axes.slice(),
    buttons: Array.from({ length: 17 }, (_, i) =>
      i === 7 ? { pressed: window.__pad.r2, touched: window.__pad.r2, value: window.__pad.r2 ? 1 : 0 } : button()),
  }];
})();
"""


def history(page) -> list[tuple[int, str]]:
    """(action, device) of every step the page holds, from its action list."""
    items = page.locator("#history li")
    return [(int(items.nth(i).get_attribute("data-action")), items.nth(i).get_attribute("data-device"))
            for i in range(items.count())]


def test_teleoperate_with_keyboard_and_gamepad_and_save(signed_in_page, live_server, shot) -> None:
    page = signed_in_page
    page.add_init_script(FAKE_GAMEPAD)
    bad: list[str] = []
    page.on("response", lambda r: bad.append(f"{r.status} {r.url}") if r.status >= 400 else None)
    del page.casog_errors[:]  # the sign-in page's own (its 401 probe before the token is kept)
    page.goto("/ui/teleop.html")
    page.locator("body[data-ready='true']").wait_for()
    expect(page.locator("#pad-status")).to_contain_text("connected")  # the page reads the (fake) gamepad
    page.locator("#phantom").select_option("default")
    page.locator("#seed").fill("4242")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#frame")).to_be_visible()
    expect(page.locator("#step")).to_have_text("0")
    frame0 = page.locator("#frame").get_attribute("src")
    assert frame0.startswith("data:image/png;base64,")

    # keyboard: one step per press; a rotation key held while pressing ↑ rotates, Shift makes it fast
    page.keyboard.press("ArrowUp")
    expect(page.locator("#step")).to_have_text("1")
    assert page.locator("#frame").get_attribute("src") != frame0
    page.keyboard.press("w")
    expect(page.locator("#step")).to_have_text("2")
    page.keyboard.down("ArrowLeft")
    page.keyboard.press("ArrowUp")
    expect(page.locator("#step")).to_have_text("3")
    page.keyboard.down("Shift")
    page.keyboard.press("ArrowUp")
    expect(page.locator("#step")).to_have_text("4")
    page.keyboard.up("Shift")
    page.keyboard.up("ArrowLeft")
    page.keyboard.press("ArrowLeft")  # rotation alone is no action: the page says why
    expect(page.locator("#note")).to_contain_text("rotation acts only while translating")
    expect(page.locator("#step")).to_have_text("4")
    assert history(page) == [(0, "keyboard"), (0, "keyboard"), (1, "keyboard"), (2, "keyboard")]
    expect(page.locator("#active-device")).to_have_text("keyboard")

    # undo takes the last step back
    page.get_by_role("button", name="Undo last step").click()
    expect(page.locator("#step")).to_have_text("3")

    # gamepad: left stick up (axes[1] negative) steps forward on the control ticks; released, it stops
    page.evaluate("window.__pad.axes[1] = -1")
    expect(page.locator("#active-device")).to_have_text("gamepad")
    page.evaluate("window.__pad.axes[1] = 0")
    page.locator("#pad-readout").filter(has_text="left stick Y 0.00").wait_for()  # a tick saw the release
    page.locator("body[data-pending='0']").wait_for()  # and a step sent before it has been answered
    steps = history(page)
    assert steps[:3] == [(0, "keyboard"), (0, "keyboard"), (1, "keyboard")]
    assert len(steps) > 3 and all(s == (0, "gamepad") for s in steps[3:]), steps
    expect(page.locator("#step")).to_have_text(str(len(steps)))

    # the action buttons: one step each
    page.get_by_role("button", name="backward", exact=True).click()
    expect(page.locator("#step")).to_have_text(str(len(steps) + 1))
    steps = history(page)
    assert steps[-1] == (5, "buttons")

    # a reload resumes the delivery (the tab keeps it) instead of losing it
    frame = page.locator("#frame").get_attribute("src")
    page.reload()
    page.locator("body[data-ready='true']").wait_for()
    expect(page.locator("#step")).to_have_text(str(len(steps)))
    assert history(page) == steps and page.locator("#frame").get_attribute("src") == frame

    # save: the stored session is a demonstration of the signed-in operator ("admin")
    page.get_by_label("Notes").fill("browser test delivery")
    page.get_by_role("button", name="Save").click()
    saved = page.locator("#saved")
    expect(saved).to_contain_text("Saved")
    episode_id = int(saved.get_attribute("data-episode-id"))
    assert page.locator("#saved-link").get_attribute("href") == f"episode.html?id={episode_id}"
    expect(page.get_by_role("button", name="Save")).to_be_disabled()
    shot(page, "teleop")

    listed = live_server.api("GET", "/episodes", params={"operator": "admin", "limit": 1000}).json()
    assert episode_id in [e["id"] for e in listed["items"]]
    ep = live_server.api("GET", f"/episodes/{episode_id}").json()
    assert ep["length"] == len(steps) and [s["action"] for s in ep["steps"][:-1]] == [a for a, _ in steps]
    assert ep["meta"]["source"] == "browser-teleop" and ep["meta"]["input_device"] == "mixed"
    assert ep["meta"]["undos"] == 1 and ep["meta"]["seed"] == 4242
    session = live_server.api("GET", f"/sessions/{ep['session_id']}").json()
    assert session["kind"] == "demonstration" and session["operator"]["anon_id"] == "admin"
    assert session["notes"] == "browser test delivery"
    assert page.casog_errors == [] and bad == [], (page.casog_errors, bad)
