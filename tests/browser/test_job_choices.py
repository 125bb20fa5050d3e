"""The jobs page's algorithm and preset choices are the library's (``GET /algorithms``), not a copy."""

from __future__ import annotations

from playwright.sync_api import Page, expect

from casog.train import ALGOS, PRESETS


def test_the_jobs_page_offers_exactly_the_librarys_algorithms_and_presets(signed_in_page: Page) -> None:
    page = signed_in_page
    del page.casog_errors[:]  # the sign-in page's own (its 401 probe before the token is kept)
    page.goto("/ui/jobs.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    algorithm, preset = page.get_by_label("Algorithm"), page.get_by_label("Preset")
    assert algorithm.locator("option").evaluate_all("os => os.map((o) => o.value)") == list(ALGOS)
    assert preset.locator("option").evaluate_all("os => os.map((o) => o.value)") == list(PRESETS)
    expect(algorithm).to_have_value("casog")  # JobCreate's defaults
    expect(preset).to_have_value("smoke")
    expect(page.locator("#preset-help")).to_contain_text("smoke: 6 + 6 steps, batch 16")
    algorithm.select_option("casog-no-per")
    expect(page.locator("#algorithm-help")).to_contain_text("Ablation of casog: per=False")
    assert page.casog_errors == []
