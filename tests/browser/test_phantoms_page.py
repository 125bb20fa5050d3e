"""The Phantoms page in real headless Chromium: the list with previews, and registering a phantom from an
uploaded mask image by clicking its outset and target on the drawn centreline (issue 29 D)."""

from __future__ import annotations

import cv2
import numpy as np
from playwright.sync_api import expect

from casog.sim.phantom import Phantom


def _click_pixel(page, x: float, y: float) -> None:
    """Click the canvas where the mask's pixel (x, y) is drawn."""
    box = page.locator("#pick-canvas").bounding_box()
    scale = box["width"] / 140  # the default's mask is 140 px wide
    page.mouse.click(box["x"] + (x + 0.5) * scale, box["y"] + (y + 0.5) * scale)


def test_register_a_phantom_from_a_mask_by_clicking(signed_in_page, live_server, tmp_path, shot) -> None:
    page = signed_in_page
    mask_file = tmp_path / "bench-mask.png"
    cv2.imwrite(str(mask_file), Phantom.default().vessel_mask.astype(np.uint8) * 255)
    del page.casog_errors[:]  # the sign-in page's own (its 401 probe before the token is kept)
    page.goto("/ui/phantoms.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("nav a[aria-current=page]")).to_have_text("Phantoms")
    default = page.locator("article[data-phantom=default]")
    expect(default).to_be_visible()
    expect(default.locator("img")).to_have_js_property("naturalWidth", 140)  # no string eval: the page's CSP

    page.locator("#f-image").set_input_files(str(mask_file))
    expect(page.locator("#pick")).to_be_visible()
    expect(page.locator("#pick-info")).to_contain_text("140×140 px")
    expect(page.locator("#f-id")).to_have_value("bench-mask")  # from the file name
    expect(page.locator("#register-btn")).to_be_disabled()  # no outset and target yet
    _click_pixel(page, 70, 139)  # the inlet, then the target
    expect(page.locator("#outset-xy")).to_have_text("(70, 139)")
    _click_pixel(page, 33, 31)
    expect(page.locator("#target-xy")).to_have_text("(33, 31)")
    page.locator("#f-id").fill("bench-from-page")
    shot(page, "phantoms-register")
    page.get_by_role("button", name="Register").click()
    card = page.locator("article[data-phantom=bench-from-page]")
    expect(card).to_be_visible()
    expect(card).to_contain_text("140×140 px")
    expect(card.locator("img")).to_have_js_property("naturalWidth", 140)
    shot(page, "phantoms")
    assert page.evaluate("document.documentElement.scrollWidth") <= 1366  # fits the laptop screen
    assert page.casog_errors == []

    r = live_server.api("GET", "/phantoms/bench-from-page")
    assert r.status_code == 200, r.text
    got = r.json()
    assert abs(got["outset_x"] - 70) <= 1.5 and abs(got["outset_y"] - 139) <= 1.5
    assert abs(got["target_x"] - 33) <= 1.5 and abs(got["target_y"] - 31) <= 1.5
    # the same id again: the server's 409 is shown, nothing else changes
    page.locator("#f-image").set_input_files(str(mask_file))
    expect(page.locator("#pick")).to_be_visible()
    _click_pixel(page, 70, 139)
    _click_pixel(page, 33, 31)
    page.locator("#f-id").fill("bench-from-page")
    page.get_by_role("button", name="Register").click()
    expect(page.get_by_role("alert")).to_contain_text("registered already")
    expect(page.locator("article.phantom-card")).to_have_count(len(live_server.api("GET", "/phantoms").json()))


def test_teleoperate_to_a_chosen_target_and_save_it(signed_in_page, live_server, shot) -> None:
    page = signed_in_page
    del page.casog_errors[:]
    page.goto("/ui/teleop.html?phantom=default&seed=4&target=92,72")  # the dead end right of B2, from the address
    page.locator("body[data-ready='true']").wait_for()
    expect(page.locator("#target option:checked")).to_contain_text("vessel end (93, 72)")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#step")).to_have_text("0")
    mark = page.locator("#target-mark")
    expect(mark).to_be_visible()
    expect(mark).to_have_attribute("data-own", "false")
    assert abs(float(mark.get_attribute("data-x")) - 92.5) < 1 and abs(float(mark.get_attribute("data-y")) - 71.6) < 1
    for _ in range(18):  # straight on from seed 4: right at B2, into that branch
        page.keyboard.press("ArrowUp")
    page.locator("body[data-pending='0']").wait_for()
    expect(page.locator("#outcome")).to_have_text("success")
    shot(page, "teleop-target")
    page.get_by_role("button", name="Save").click()
    saved = page.locator("#saved")
    expect(saved).to_contain_text("Saved")
    ep = live_server.api("GET", f"/episodes/{saved.get_attribute('data-episode-id')}").json()
    assert ep["meta"]["target"] == [float(mark.get_attribute("data-x")), float(mark.get_attribute("data-y"))]
    assert ep["outcome"] == "success"

    # the phantom's own target: the same keys do not deliver
    page.locator("#target").select_option("")
    page.get_by_role("button", name="Start").click()
    expect(page.locator("#step")).to_have_text("0")
    expect(mark).to_have_attribute("data-own", "true")
    for _ in range(18):
        page.keyboard.press("ArrowUp")
    page.locator("body[data-pending='0']").wait_for()
    expect(page.locator("#step")).to_have_text("18")
    expect(page.locator("#outcome")).not_to_have_text("success")
    assert page.casog_errors == []


def test_operators_page_gives_per_phantom_figures(signed_in_page, live_server) -> None:
    page = signed_in_page
    # a demonstration on another phantom than the seeded ones: the table has a row for each
    ph = Phantom.generate(5)
    r = live_server.api("POST", "/phantoms", json={"definition": ph.to_json()})
    assert r.status_code in (200, 201), r.text
    r = live_server.api("POST", "/teleop/save", json={"phantom_id": ph.id, "seed": 1, "actions": [0, 0, 0]})
    assert r.status_code in (200, 201), r.text
    del page.casog_errors[:]
    page.goto("/ui/operators.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    rows = page.locator("#by-phantom tbody tr")
    expected = {}
    for p in live_server.api("GET", "/phantoms").json():
        st = live_server.api("GET", "/operators/stats", params={"phantom": p["id"], "kind": "demonstration"}).json()
        if st["overall"]:
            expected[p["id"]] = f"{st['overall']['successes']}/{st['overall']['episodes']}"
    assert {"default", ph.id} <= set(expected)
    expect(rows).to_have_count(len(expected))
    for pid, success in expected.items():
        expect(page.locator(f'#by-phantom tr[data-phantom="{pid}"] td').nth(1)).to_have_text(success)
    # the phantom filter narrows it to one row
    page.locator("#f-phantom").select_option(ph.id)
    page.get_by_role("button", name="Update").click()
    expect(rows).to_have_count(1)
    expect(page.locator(f'#by-phantom tr[data-phantom="{ph.id}"]')).to_be_visible()
    assert page.casog_errors == []
