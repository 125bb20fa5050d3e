"""Issue 32's done-when, in Chromium and following only the pages: an admin invites two people on the People
page; the first signs in with her link, demonstrates in teleoperation and uploads a session from the
sessions panel (progress bar); the second signs in with his, reviews (a span on her demonstration),
composes a dataset of just her upload with the datasets filter, trains on it and deploys the model
(overriding the gate); each action is credited to the right person, checked through the API and the pages.

A server of its own: the fake trainer and the fake policy (fast), no seeded demonstrations, no viewer."""

from __future__ import annotations

import json
import re
import secrets
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import expect

from backend.settings import Settings
from tests.backend.conftest import FAKE_POLICY_LOADER, FAKE_TRAINER
from tests.backend.fakes import make_episode, npz_bytes, spec_steps
from tests.browser.conftest import VIEWPORT, LiveServer, _free_port, running_server, sign_in

JOB_BOUND_MS = 120_000  # a bound, not an expectation: the fake trainer takes a few seconds on a loaded machine


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    root = tmp_path_factory.mktemp("lab")
    settings = Settings(database_url=f"sqlite:///{root / 'casog.db'}", data_dir=root / "data",
                        environment="development", require_auth=True,
                        admin_token="casog_lab_" + secrets.token_hex(24), embedded_worker=True,
                        trainer_command=FAKE_TRAINER, policy_loader=FAKE_POLICY_LOADER, eval_episodes=3,
                        heartbeat_interval_s=0.5, viewer_port=_free_port(), _env_file=None)
    with running_server(settings, viewer=False) as server:
        yield server


def person_page(browser, lab: LiveServer, link: str):
    """A browser of its own (a person's laptop), signed in by opening the sign-in link."""
    context = browser.new_context(viewport=VIEWPORT, base_url=lab.url)
    page = context.new_page()
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.casog_errors = errors
    page.goto(link)
    expect(page).to_have_url(re.compile(r"/ui/episodes\.html$"))  # the link is gone from the address bar
    return page


def ready(page) -> None:
    page.locator("html[data-ready=true]").wait_for(state="attached")


def invite(page, name: str, role: str) -> str:
    page.get_by_label("Name").fill(name)
    page.get_by_label("Role").select_option(role)
    page.get_by_role("button", name="Invite").click()
    expect(page.locator("#secret-what")).to_contain_text(f"{name} ({role}) is invited")
    link = page.locator("#secret-value").input_value()
    assert link.startswith(page.url.split("/ui/")[0] + "/ui/signin.html#invite=casog_"), link
    expect(page.locator(f'#people tr[data-person="{name}"] li[data-kind="link"]')).to_have_count(1)
    return link


def test_two_people_invited_demonstrate_upload_review_and_deploy_each_credited(browser, lab, tmp_path: Path,
                                                                               shot) -> None:
    admin_ctx = browser.new_context(viewport=VIEWPORT, base_url=lab.url)
    admin = sign_in(admin_ctx.new_page(), lab.token)
    admin.goto("/ui/people.html")
    ready(admin)
    vera_link = invite(admin, "Vera Volunteer", "volunteer")
    rui_link = invite(admin, "Rui Reviewer", "deployer")
    shot(admin, "people")

    # ---- Vera: her link signs her in (once), she demonstrates in teleoperation, then uploads a session
    vera = person_page(browser, lab, vera_link)
    expect(vera.locator(".nav-user")).to_contain_text("Vera Volunteer")
    assert lab.api("POST", "/auth/redeem", json={"link": vera_link.split("#invite=")[1]}).status_code == 401
    vera.goto("/ui/teleop.html")
    vera.locator("body[data-ready='true']").wait_for()
    vera.locator("#phantom").select_option("default")
    vera.locator("#seed").fill("7")
    vera.get_by_role("button", name="Start").click()
    expect(vera.locator("#step")).to_have_text("0")
    for n in (1, 2, 3):
        vera.keyboard.press("ArrowUp")
        expect(vera.locator("#step")).to_have_text(str(n))
    vera.get_by_role("button", name="Save").click()
    expect(vera.locator("#saved")).to_contain_text("Saved")
    demo_id = int(vera.locator("#saved").get_attribute("data-episode-id"))

    upload = tmp_path / "bench-a.npz"
    upload.write_bytes(npz_bytes(make_episode([0, 0, 5, 0], operator="vera-bench", seed=11, name="bench-a")))
    vera.goto("/ui/episodes.html")
    ready(vera)
    vera.get_by_label("Files").set_input_files(str(upload))
    vera.get_by_label("Robot (optional)").fill("bench robot 7")
    vera.get_by_role("button", name="Upload").click()
    status = vera.locator("#upload-status")
    expect(status).to_contain_text("Stored session")
    value, top = vera.locator("#upload-progress").evaluate("b => [b.value, b.max]")
    assert value == top >= upload.stat().st_size, (value, top)  # the bar ran full, counting the form's bytes
    session_id = int(status.get_attribute("data-session"))
    expect(vera.locator(f'#sessions tbody tr[data-session-id="{session_id}"]')).to_contain_text("vera-bench")
    expect(vera.locator("#episodes tbody tr", has_text="bench-a")).to_contain_text("vera-bench")  # a new operator
    # a bad file: the server's reason, plainly, and nothing stored
    bad = tmp_path / "broken.npz"
    bad.write_bytes(b"not an npz")
    vera.get_by_label("Files").set_input_files(str(bad))
    vera.get_by_role("button", name="Upload").click()
    expect(vera.get_by_role("alert")).to_contain_text("broken.npz")
    expect(status).to_have_text("Nothing was stored.")
    shot(vera, "sessions-upload")

    # ---- Rui: reviews her demonstration, composes a dataset of just her upload, trains and deploys
    rui = person_page(browser, lab, rui_link)
    expect(rui.locator(".nav-user")).to_contain_text("Rui Reviewer")
    rui.goto(f"/ui/episode.html?id={demo_id}")
    ready(rui)
    rui.get_by_label("From step").fill("0")
    rui.get_by_label("To step").fill("1")
    rui.get_by_label("Label", exact=True).fill("slow-start")
    rui.get_by_role("button", name="Add span").click()
    expect(rui.get_by_role("status")).to_contain_text("added")
    expect(rui.locator('#span-list li[data-label="slow-start"]')).to_contain_text("Rui Reviewer")

    rui.goto("/ui/datasets.html")
    ready(rui)
    rui.get_by_label("Session", exact=True).select_option(str(session_id))
    rui.get_by_label("Robot", exact=True).select_option("bench robot 7")
    expect(rui.locator("#match-count")).to_have_attribute("data-count", "1")
    rui.locator("#d-name").fill("vera-bench")
    rui.get_by_role("button", name="Create dataset").click()
    row = rui.locator("#datasets tbody tr", has_text="vera-bench")
    expect(row).to_have_count(1)
    [ds] = [d for d in lab.api("GET", "/datasets").json() if d["name"] == "vera-bench"]
    assert ds["n_episodes"] == 1 and ds["filter"]["session_id"] == session_id

    rui.goto(f"/ui/jobs.html?dataset_id={ds['id']}")
    ready(rui)
    expect(rui.get_by_label("Dataset")).to_have_value(str(ds["id"]))
    rui.get_by_label("Overrides (JSON, optional)").fill(json.dumps(spec_steps(3)))
    rui.get_by_role("button", name="Start job").click()
    expect(rui.get_by_role("status")).to_contain_text("queued")
    expect(rui.locator("#detail-status [data-status]")).to_have_attribute(  # any end: a failure stops the wait
        "data-status", re.compile(r"^(succeeded|failed|cancelled)$"), timeout=JOB_BOUND_MS)
    [job] = [j for j in lab.api("GET", "/jobs").json()["items"] if j["dataset_id"] == ds["id"]]
    assert job["status"] == "succeeded", job.get("error")
    rui.get_by_role("link", name=re.compile(f"model {job['model_id']} \\(deploy")).click()
    model_row = rui.locator(f"#model-{job['model_id']}")
    model_row.get_by_role("button", name=re.compile(r"^Deploy \S+ anyway")).click()  # 3 deliveries < 20
    model_row.locator(f"#override-{job['model_id']}").fill("bench trial, Rui at the stop button")
    model_row.get_by_role("button", name="Deploy with override").click()
    expect(model_row).to_have_attribute("data-deployed", "true")
    expect(model_row.locator(".gate-override")).to_contain_text("Overridden by Rui Reviewer")
    shot(rui, "models-deployed-by-person")

    # ---- each action is credited to the right person
    demo = lab.api("GET", f"/episodes/{demo_id}").json()
    teleop_session = lab.api("GET", f"/sessions/{demo['session_id']}").json()
    assert (teleop_session["operator"]["anon_id"], teleop_session["uploaded_by"]) == ("Vera Volunteer",
                                                                                      "Vera Volunteer")
    uploaded = lab.api("GET", f"/sessions/{session_id}").json()
    assert (uploaded["uploaded_by"], uploaded["operator"]["anon_id"], uploaded["robot"]) == (
        "Vera Volunteer", "vera-bench", "bench robot 7")
    assert [(s["label"], s["author"]) for s in demo["spans"]] == [("slow-start", "Rui Reviewer")]
    current = lab.api("GET", "/deployments/current").json()
    assert (current["model_id"], current["deployed_by"], current["override_by"]) == (
        job["model_id"], "Rui Reviewer", "Rui Reviewer")

    # ---- Rui signs out everywhere: his browser is signed out, Vera's is not
    rui.goto("/ui/signin.html")
    ready(rui)
    rui.once("dialog", lambda d: d.accept())
    with rui.expect_navigation(url=re.compile(r"/ui/signin\.html$")):  # signed out, back to the sign-in page
        rui.get_by_role("button", name="Sign out everywhere").click()
    rui.goto("/ui/episodes.html")
    expect(rui).to_have_url(re.compile(r"/ui/signin\.html\?next="))  # his session is revoked
    vera.goto("/ui/episodes.html")
    ready(vera)
    expect(vera.locator(".nav-user")).to_contain_text("Vera Volunteer")
    admin.goto("/ui/people.html")
    ready(admin)
    expect(admin.locator('#people tr[data-person="Rui Reviewer"]')).to_contain_text("none live")
    # Vera signs out (this browser only): her session ends on the server too
    vera_token = vera.evaluate("() => sessionStorage.getItem('casog.token')")
    with vera.expect_navigation(url=re.compile(r"/ui/signin\.html$")):
        vera.get_by_role("button", name="Sign out", exact=True).click()
    assert lab.api("GET", "/auth/whoami", headers={"Authorization": f"Bearer {vera_token}"}).status_code == 401
    assert vera.casog_errors == [] and rui.casog_errors == []  # no page script failed
    admin_ctx.close()
    vera.context.close()
    rui.context.close()
