"""Secure by default in a real browser: the sign-in link ``casog serve`` prints opens the pages in one
click (and leaves no token in the address bar), the pages run under their Content-Security-Policy without a
violation, and ``/docs`` renders with no network beyond the service."""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import Page, expect

PAGES = ["episodes", "operators", "datasets", "jobs", "models", "teleop", "signin"]


def csp_violations(page: Page) -> list[str]:
    return [e for e in page.casog_errors if "Content Security Policy" in e or "Refused to" in e]


@pytest.mark.parametrize("start", ["signin.html", "jobs.html"])
def test_the_sign_in_link_opens_the_pages_in_one_click(page: Page, live_server, start: str) -> None:
    page.goto(f"/ui/{start}#token={live_server.token}")
    landing = "episodes" if start == "signin.html" else "jobs"
    expect(page).to_have_url(re.compile(rf"/ui/{landing}\.html$"))  # the token left the address bar
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator(".nav-user")).to_contain_text("admin")
    assert live_server.token not in page.url
    assert page.evaluate("sessionStorage.getItem('casog.token')") == live_server.token
    assert page.evaluate("localStorage.getItem('casog.token')") is None  # this tab only, as the form's default
    assert not any(live_server.token in h for h in page.evaluate("[location.href, document.referrer]"))
    assert csp_violations(page) == []


def test_a_wrong_sign_in_link_says_so_and_stays_on_sign_in(page: Page) -> None:
    page.goto("/ui/signin.html#token=casog_not-a-real-token")
    expect(page.get_by_role("alert")).to_contain_text("unknown or revoked")
    expect(page).to_have_url(re.compile(r"/ui/signin\.html$"))
    assert page.evaluate("sessionStorage.getItem('casog.token')") is None


@pytest.mark.parametrize("name", PAGES)
def test_every_page_runs_under_its_csp_without_a_violation(page: Page, live_server, name: str) -> None:
    page.goto(f"/ui/episodes.html#token={live_server.token}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    response = page.goto(f"/ui/{name}.html")
    assert "script-src 'self';" in response.headers["content-security-policy"]
    assert response.headers["x-frame-options"] == "DENY"
    page.locator("[data-ready=true]").first.wait_for(state="attached")  # teleop marks <body>, the rest <html>
    expect(page.locator(".nav-user")).to_contain_text("admin")  # common.js and the page's module ran
    if name == "teleop":  # its style sheet (once an inline <style>) applies
        assert page.evaluate("getComputedStyle(document.querySelector('.teleop')).display") == "grid"
    assert csp_violations(page) == [], page.casog_errors


def test_docs_render_offline(page: Page, live_server) -> None:
    outside: list[str] = []

    def only_the_service(route) -> None:
        if route.request.url.startswith(live_server.url):
            route.continue_()
        else:
            outside.append(route.request.url)
            route.abort()

    page.context.route("**/*", only_the_service)
    page.goto("/docs")
    expect(page.locator(".swagger-ui .info .title")).to_contain_text("casog")
    expect(page.locator(".opblock-tag-section").first).to_be_visible()
    assert outside == [] and csp_violations(page) == [], (outside, page.casog_errors)
