"""The pages in a real browser against a real server (``live_server``): sign-in, the episode list and its
filters, the episode review page, the operators table, datasets, a real ``smoke`` training job followed to
its end, deploying its model, and failing requests shown as the server's readable message.

Each test also saves a screenshot of its page (``shot``); they are the README's screenshots.
"""

from __future__ import annotations

import importlib.util
import json
import re
import time
import uuid
import zipfile
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect

from tests.waiting import HANG_BOUND_MS, HANG_BOUND_S

# The real smoke preset trains, evaluates and scores TD errors in under a minute on an idle machine; the
# bound (tests/waiting.py) only tells a hung job from one on a busy machine.
JOB_TIMEOUT_MS = HANG_BOUND_MS


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    """Every test also fails when a page script threw (an uncaught exception or rejection)."""
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def api_json(live_server, method: str, path: str, **kw):
    r = live_server.api(method, path, **kw)
    assert r.status_code < 400, r.text
    return r.json()


def error_message(live_server, method: str, path: str, **kw) -> str:
    r = live_server.api(method, path, **kw)
    assert r.status_code >= 400, r.text
    return r.json()["error"]["message"]


def goto(page: Page, url: str) -> None:
    """Open a page and wait until its script has attached its handlers and loaded its first data."""
    page.goto(url)
    page.locator("html[data-ready=true]").wait_for(state="attached")


def banner(page: Page):
    return page.get_by_role("alert")


# ----------------------------------------------------------------------------- sign-in
def test_sign_in_shows_name_and_scopes_and_a_bad_token_is_refused(page: Page, live_server, shot) -> None:
    goto(page, "/ui/signin.html")
    page.get_by_label("API token").fill("casog_not-a-real-token")
    page.get_by_label("API token").press("Enter")  # the form submits on Enter
    expected = error_message(live_server, "GET", "/auth/whoami", headers={"Authorization": "Bearer casog_nope"})
    expect(banner(page)).to_contain_text(expected)
    expect(page.locator("#result")).to_be_hidden()
    assert page.evaluate("sessionStorage.getItem('casog.token')") is None

    page.get_by_label("API token").fill(live_server.token)
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#who-name")).to_have_text("admin")
    expect(page.locator("#who-scopes")).to_contain_text("admin")
    expect(banner(page)).to_have_count(0)
    expect(page.locator(".nav-user")).to_contain_text("admin")
    shot(page, "signin")
    page.get_by_role("link", name="Continue").click()
    expect(page).to_have_url(re.compile(r"/ui/episodes\.html"))


def test_a_page_without_a_token_sends_to_sign_in_and_back(page: Page, live_server) -> None:
    goto(page, "/ui/operators.html")
    expect(page).to_have_url(re.compile(r"/ui/signin\.html\?next=operators\.html"))
    page.get_by_label("API token").fill(live_server.token)
    page.get_by_label("API token").press("Enter")
    page.get_by_role("link", name="Continue").click()
    expect(page).to_have_url(re.compile(r"/ui/operators\.html"))
    expect(page.locator("#stats tbody tr")).to_have_count(5)


# ----------------------------------------------------------------------------- episodes
def test_filter_episodes_by_operator_and_page_through(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    goto(page, "/ui/episodes.html")
    everything = api_json(live_server, "GET", "/episodes", params={"limit": 1})["total"]
    expect(page.locator("#episode-total")).to_have_attribute("data-total", str(everything))
    expect(page.locator("#episodes tbody tr")).to_have_count(min(everything, 20))
    # the page's default kind is "demonstration", for the sessions as for the episodes (other tests of
    # this server store autonomous deliveries too)
    demos = [s for s in api_json(live_server, "GET", "/sessions") if s["kind"] == "demonstration"]
    expect(page.locator("#sessions tbody tr")).to_have_count(len(demos))
    shot(page, "episodes")

    page.get_by_role("button", name="Next →").click()
    expect(page.locator("#page-label")).to_have_text(f"21–{min(40, everything)} of {everything}")

    page.get_by_label("Operator").select_option("V3")
    page.get_by_role("button", name="Apply filters").click()
    v3 = api_json(live_server, "GET", "/episodes", params={"operator": "V3", "limit": 1000})
    assert 0 < v3["total"] < everything
    expect(page.locator("#episode-total")).to_have_attribute("data-total", str(v3["total"]))
    rows = page.locator("#episodes tbody tr")
    expect(rows).to_have_count(v3["total"])
    assert set(rows.locator("td.operator").all_inner_texts()) == {"V3"}
    assert [int(x) for x in rows.evaluate_all("rs => rs.map(r => r.dataset.episodeId)")] == [e["id"] for e in v3["items"]]
    expect(page.locator("#sessions tbody tr")).to_have_count(1)  # the sessions follow the operator filter
    assert "operator=V3" in page.url  # the filter is in the address, to share or reload

    page.get_by_label("Outcome").select_option("torque")
    page.get_by_label("Outcome").press("Enter")
    none = api_json(live_server, "GET", "/episodes", params={"operator": "V3", "outcome": "torque"})["total"]
    expect(page.locator("#episode-total")).to_have_attribute("data-total", str(none))


def test_episode_page_scrubs_frames_and_saves_flags(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    ep = api_json(live_server, "GET", "/episodes", params={"operator": "V5", "limit": 1})["items"][0]
    goto(page, f"/ui/episode.html?id={ep['id']}")
    expect(page.locator("#title")).to_contain_text(ep["name"])
    frame, label = page.locator("#frame"), page.locator("#step-label")
    expect(frame).to_have_attribute("data-t", "0")
    expect(label).to_have_text(f"t = 0 of {ep['length']}")
    first_src = frame.get_attribute("src")
    assert first_src and first_src.startswith("blob:")
    expect(page.locator("#charts svg.chart")).to_have_count(4)  # action, reward, torque, TD error
    expect(page.locator('[data-chart="reward"] path[data-series="reward"]')).to_have_attribute("d", re.compile(r"^M.*L"))

    page.locator("#title").click()  # focus on the page, not in a field: ← / → move the step
    page.keyboard.press("ArrowRight")
    page.keyboard.press("ArrowRight")
    expect(label).to_have_text(f"t = 2 of {ep['length']}")
    expect(frame).to_have_attribute("data-t", "2")
    assert frame.get_attribute("src") != first_src
    page.keyboard.press("ArrowLeft")
    expect(frame).to_have_attribute("data-t", "1")
    page.get_by_label("Step t").focus()
    page.keyboard.press("End")
    expect(frame).to_have_attribute("data-t", str(ep["length"]))
    page.get_by_role("button", name="Previous step").click()
    expect(label).to_have_text(f"t = {ep['length'] - 1} of {ep['length']}")
    step = api_json(live_server, "GET", f"/episodes/{ep['id']}")["steps"][ep["length"] - 1]
    expect(page.locator("#step-details")).to_contain_text(step["action_name"])

    page.get_by_label("Vessel mask").check()
    expect(frame).to_have_attribute("data-t", "mask")
    page.get_by_label("Observation").check()
    expect(frame).to_have_attribute("data-t", str(ep["length"] - 1))
    masks_src = frame.get_attribute("src")
    page.get_by_label("Camera view").check()
    expect(frame).to_have_attribute("data-view", "camera")
    expect(frame).to_have_attribute("data-t", str(ep["length"] - 1))
    assert frame.get_attribute("src") != masks_src
    assert page.evaluate("document.getElementById('frame').naturalWidth") == 3 * 140  # drawn at 3x
    page.keyboard.press("ArrowLeft")  # the scrubber steps the camera view too
    expect(frame).to_have_attribute("data-t", str(ep["length"] - 2))
    page.get_by_label("Observation").check()

    page.get_by_label("Flags (comma-separated)").fill("needs-review, wire-slipped")
    page.get_by_role("textbox", name="Notes").fill("checked in the browser test")
    page.get_by_role("button", name="Save flags and notes").click()
    expect(page.get_by_role("status")).to_contain_text("saved")
    saved = api_json(live_server, "GET", f"/episodes/{ep['id']}")
    assert saved["flags"] == ["needs-review", "wire-slipped"] and saved["notes"] == "checked in the browser test"
    expect(page.locator("#flag-chips .flag")).to_have_count(2)

    goto(page, "/ui/episodes.html?flag=needs-review")  # the flag filter finds it
    expect(page.locator("#episodes tbody tr")).to_have_count(1)
    expect(page.locator("#episodes tbody tr")).to_have_attribute("data-episode-id", str(ep["id"]))


def test_replay_viewer_button_opens_the_link_or_shows_why_not(signed_in_page: Page, live_server) -> None:
    page = signed_in_page
    ep = api_json(live_server, "GET", "/episodes", params={"limit": 1})["items"][0]
    asked: list[str] = []

    def refuse(route) -> None:
        asked.append(route.request.url)
        route.fulfill(status=503, content_type="application/json",
                      body=json.dumps({"error": {"code": "unavailable", "message": "the replay viewer is not running"}}))

    page.route("**/api/v1/viewer/link*", refuse)
    goto(page, f"/ui/episode.html?id={ep['id']}")
    expect(page.locator("#frame")).to_have_attribute("data-t", "0")
    page.get_by_role("button", name=re.compile("Open in replay viewer")).click()
    expect(banner(page)).to_contain_text("the replay viewer is not running")
    assert f"episode_id={ep['id']}" in asked[0]
    start = time.monotonic()  # the tab opened for it is closed again (Playwright's events pump while it waits)
    while len(page.context.pages) > 1 and time.monotonic() - start < HANG_BOUND_S:
        page.wait_for_timeout(100)
    assert len(page.context.pages) == 1

    page.unroute("**/api/v1/viewer/link*")
    page.route("**/api/v1/viewer/link*", lambda route: route.fulfill(
        status=200, content_type="application/json", body=json.dumps({"url": "/healthz?viewer=1"})))
    with page.context.expect_page() as new_tab:
        page.get_by_role("button", name=re.compile("Open in replay viewer")).click()
    tab = new_tab.value
    tab.wait_for_url(re.compile(r"/healthz\?viewer=1$"))
    expect(banner(page)).to_have_count(0)


def test_operators_table_matches_the_api(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    goto(page, "/ui/operators.html")
    stats = api_json(live_server, "GET", "/operators/stats")
    heads = page.locator("#stats thead th")
    expect(heads).to_have_count(1 + len(stats["operators"]) + 1)
    assert heads.all_inner_texts()[1:] == [o["operator"] for o in stats["operators"]] + ["Mean"]
    success = page.locator('#stats tr[data-row="success"] td')
    assert success.all_inner_texts() == [f"{o['successes']}/{o['episodes']}" for o in stats["operators"]] + [
        f"{stats['overall']['successes']}/{stats['overall']['episodes']}"]
    reward = page.locator('#stats tr[data-row="reward"] td').all_inner_texts()
    assert reward[0] == f"{stats['operators'][0]['mean_episode_reward']:.2f}"
    shot(page, "operators")


# ----------------------------------------------------------------------------- datasets
def test_compose_a_dataset_from_a_filter_delete_and_freeze(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    goto(page, "/ui/datasets.html")
    everything = api_json(live_server, "GET", "/episodes", params={"limit": 1})["total"]
    expect(page.locator("#match-count")).to_have_attribute("data-count", str(everything))
    page.get_by_label("Operator").select_option("V2")
    v2 = api_json(live_server, "GET", "/episodes", params={"operator": "V2", "limit": 1})["total"]
    expect(page.locator("#match-count")).to_have_attribute("data-count", str(v2))  # shown before creating

    name = f"v2-only-{uuid.uuid4().hex[:6]}"
    page.get_by_label("Name").fill(name)
    page.get_by_label("Description (optional)").fill("the second volunteer")
    page.get_by_label("Name").press("Enter")
    row = page.locator(f'#datasets tbody tr[data-name="{name}"]')
    expect(row).to_be_visible()
    expect(row.locator("td").nth(3)).to_have_text(str(v2))
    expect(row).to_contain_text("editable")
    [ds] = [d for d in api_json(live_server, "GET", "/datasets") if d["name"] == name]
    assert ds["n_episodes"] == v2 and ds["filter"]["operator"] == "V2" and ds["frozen_at"] is None
    shot(page, "datasets")

    page.once("dialog", lambda d: d.accept())
    row.get_by_role("button", name=f"Delete dataset {name}").click()
    expect(row).to_have_count(0)
    assert live_server.api("GET", f"/datasets/{ds['id']}").status_code == 404

    # freeze one by hand: it is marked frozen and can no longer be deleted
    frozen = f"frozen-{uuid.uuid4().hex[:6]}"
    page.get_by_label("Name").fill(frozen)
    page.get_by_label("Name").press("Enter")
    row = page.locator(f'#datasets tbody tr[data-name="{frozen}"]')
    page.once("dialog", lambda d: d.accept())
    row.get_by_role("button", name=f"Freeze dataset {frozen}").click()
    expect(row).to_contain_text("frozen")
    expect(row.get_by_role("button", name=f"Delete dataset {frozen}")).to_have_count(0)
    [ds] = [d for d in api_json(live_server, "GET", "/datasets") if d["name"] == frozen]
    assert ds["frozen_at"] is not None


def test_export_a_dataset_as_lerobot_from_the_page(signed_in_page: Page, live_server, tmp_path) -> None:
    pytest.importorskip("pyarrow", reason="the interchange extra")
    page = signed_in_page
    name = f"export-{uuid.uuid4().hex[:6]}"
    ids = [e["id"] for e in api_json(live_server, "GET", "/episodes", params={"limit": 3})["items"]]
    assert live_server.api("POST", "/datasets", json={"name": name, "episode_ids": ids}).status_code == 201
    goto(page, "/ui/datasets.html")
    row = page.locator(f'#datasets tbody tr[data-name="{name}"]')
    row.get_by_label(f"Export format of dataset {name}").select_option("lerobot")
    with page.expect_download() as info:
        row.get_by_role("button", name=f"Export dataset {name} as a zip").click()
    download = info.value
    assert download.suggested_filename == f"{name}-lerobot.zip"
    path = tmp_path / "ds.zip"
    download.save_as(path)
    with zipfile.ZipFile(path) as zf:
        names = set(zf.namelist())
        info_json = json.loads(zf.read("meta/info.json"))
    assert "annotations.json" in names and info_json["total_episodes"] == len(ids)


def test_failing_requests_show_the_servers_message(signed_in_page: Page, live_server) -> None:
    page = signed_in_page
    goto(page, "/ui/datasets.html")
    expect(page.locator("#match-count")).to_have_attribute("data-count", re.compile(r"\d+"))
    page.get_by_role("button", name="Create dataset").click()  # no name
    expected = error_message(live_server, "POST", "/datasets", json={"name": ""})
    expect(banner(page)).to_contain_text(expected)
    expect(banner(page)).to_contain_text("field name")
    page.get_by_role("button", name="Dismiss the error").click()
    expect(banner(page)).to_have_count(0)

    goto(page, "/ui/jobs.html")
    page.locator("#j-dataset").evaluate("s => s.add(new Option('a dataset that is gone', '987654'))")
    page.get_by_label("Dataset").select_option("987654")
    page.get_by_role("button", name="Start job").click()
    expected = error_message(live_server, "POST", "/jobs", json={"dataset_id": 987654})
    expect(banner(page)).to_contain_text(expected)

    page.get_by_label("Overrides (JSON, optional)").fill("{not json")
    page.get_by_role("button", name="Start job").click()
    expect(banner(page)).to_contain_text("Overrides must be a JSON object")


# ----------------------------------------------------------------------------- jobs → models → deploy
def test_smoke_job_runs_to_success_and_its_model_is_deployed(signed_in_page: Page, live_server, shot) -> None:
    page = signed_in_page
    name = f"smoke-{uuid.uuid4().hex[:6]}"
    ds = api_json(live_server, "POST", "/datasets", json={"name": name, "filter": {"operator": "V1"}})

    goto(page, f"/ui/jobs.html?dataset_id={ds['id']}")
    expect(page.get_by_label("Dataset")).to_have_value(str(ds["id"]))
    page.get_by_label("Algorithm").select_option("casog")
    page.get_by_label("Preset").select_option("smoke")
    page.get_by_label("Seed").fill("3")
    page.get_by_role("button", name="Start job").click()
    expect(page.get_by_role("status")).to_contain_text("queued")
    [job] = [j for j in api_json(live_server, "GET", "/jobs")["items"] if j["dataset_id"] == ds["id"]]
    assert (job["algorithm"], job["preset"], job["seed"]) == ("casog", "smoke", 3)
    expect(page.locator("#detail-h")).to_contain_text(f"Job #{job['id']}")

    # The page follows the job by itself (polling): no reload from here on.
    # Waiting for any end, not for success: a job that fails ends the wait at once, with its error.
    expect(page.locator("#detail-status [data-status]")).to_have_attribute(
        "data-status", re.compile(r"^(succeeded|failed|cancelled)$"), timeout=JOB_TIMEOUT_MS)
    ended = api_json(live_server, "GET", f"/jobs/{job['id']}")
    assert ended["status"] == "succeeded", ended.get("error")
    expect(page.locator("#detail-status [data-status]")).to_have_attribute("data-status", "succeeded")
    expect(page.locator(f'#jobs tr[data-job-id="{job["id"]}"]')).to_have_attribute("data-status", "succeeded")
    expect(page.locator("#loss-chart path[data-series]").first).to_have_attribute("d", re.compile(r"^M.*L"))
    expect(page.locator('#td-chart path[data-series="td_train"]')).to_have_attribute("d", re.compile(r"^M"))
    expect(page.locator("#poll-state")).to_have_text("")  # nothing live any more: polling stopped
    job = api_json(live_server, "GET", f"/jobs/{job['id']}")
    assert job["status"] == "succeeded" and job["model_id"] is not None, job
    # the run spec the trainer ran, and its TensorBoard event files (the real trainer writes them)
    spec = page.locator("#detail-spec")
    expect(spec.locator("summary")).to_contain_text(f"({job['config']['pretrain_steps'] + job['config']['rl_steps']} steps)")
    spec.locator("summary").click()
    assert json.loads(spec.locator("pre").inner_text()) == job["config"]
    if importlib.util.find_spec("tensorboard") is not None:
        with page.expect_download() as info:
            page.get_by_role("button", name=f"Download the TensorBoard event files of job {job['id']}").click()
        assert info.value.suggested_filename == f"job-{job['id']}-tensorboard.zip"
        with zipfile.ZipFile(info.value.path()) as zf:
            assert any("tfevents" in n for n in zf.namelist()), zf.namelist()
    shot(page, "jobs")

    page.get_by_role("link", name=re.compile(f"model {job['model_id']} \\(deploy")).click()
    expect(page).to_have_url(re.compile(r"/ui/models\.html"))
    row = page.locator(f"#model-{job['model_id']}")
    expect(row).to_contain_text(ds["name"])
    model = api_json(live_server, "GET", f"/models/{job['model_id']}")
    # greedy (the table's columns), sampled and per-control (a column each) on the default phantom, then greedy
    # on the held-out phantoms (under the success rate)
    ev, *others, unseen = model["evaluations"]
    success = row.locator("td").nth(1)
    expect(success).to_have_text(f"{100 * ev['success_rate']:.2f} %unseen {100 * unseen['success_rate']:.0f} %")
    expect(success.locator("[data-phantom-set=held-out]")).to_have_attribute(
        "title", re.compile(f"^{unseen['n_episodes']} greedy deliveries on 10 unseen phantoms: generated-"))
    assert [e["selection"] for e in others] == ["sampled", "controls"] and unseen["phantom_set"] == "held-out"
    for other in others:
        s = other["selection"]
        expect(row.locator(f"td.{s}-cell > .num")).to_have_text(f"{100 * other['success_rate']:.2f} %")
        expect(row.locator(f".gate-{s}")).to_have_attribute("data-gate", model[f"gate_{s}"]["status"])
    expect(row.locator("td").nth(4)).to_have_text(f"{ev['episode_reward_mean']:.2f}")
    # A smoke model evaluated on 3 deliveries fails the deployment gate: deployed only with a reason.
    assert model["gate"]["status"] == "fail", model["gate"]
    gate = row.locator("td.gate")
    expect(gate).to_have_attribute("data-gate", "fail")
    expect(gate.locator(".gate-reasons li")).to_have_text(model["gate"]["reasons"])
    expect(gate).to_contain_text("3 deliveries (≥ 20)")
    expect(row.get_by_role("button", name=re.compile(r"^Deploy \S+ anyway"))).to_be_visible()
    row.get_by_role("button", name=re.compile(r"^Deploy \S+ anyway")).click()
    row.get_by_role("button", name="Deploy with override").click()  # no reason: the server refuses
    refused = error_message(live_server, "POST", "/deployments", json={"model_id": model["id"]})
    expect(banner(page)).to_contain_text(refused)
    assert "does not pass the deployment gate" in refused
    row.get_by_label(f"Reason for overriding the gate ({model['name']}:v{model['version']})", exact=True).fill(
        "browser smoke test of the pipeline")
    row.get_by_role("button", name="Deploy with override").click()
    expect(row).to_have_attribute("data-deployed", "true", timeout=HANG_BOUND_MS)  # loads the real model
    expect(row.locator(".pill.deployed")).to_have_text("deployed")
    expect(row.locator("td.gate")).to_have_attribute("data-gate", "overridden")
    expect(row.locator(".gate-override")).to_contain_text("Overridden by admin")
    expect(row.locator(".gate-override q")).to_have_text("browser smoke test of the pipeline")
    expect(page.locator("#serving")).to_have_text(f"{model['name']}:v{model['version']}")
    assert api_json(live_server, "GET", "/deployments/current")["model_id"] == job["model_id"]
    expect(page.locator('#models tr[data-deployed="true"]')).to_have_count(1)
    shot(page, "models")

    # The model's TD errors on the dataset's episodes show on the episode page.
    ep_id = ds["episode_ids"][0]
    goto(page, f"/ui/episode.html?id={ep_id}")
    expect(page.get_by_label("TD error of")).to_have_value(str(job["model_id"]))
    expect(page.locator('[data-chart="td"] path[data-series="TD error"]')).to_have_attribute("d", re.compile(r"^M.*L"))
    page.locator("#title").click()
    for _ in range(5):
        page.keyboard.press("ArrowRight")
    expect(page.locator("#frame")).to_have_attribute("data-t", "5")
    shot(page, "episode")


def test_models_page_shows_the_gates_verdict(signed_in_page: Page, live_server, shot) -> None:
    """Pass (with the numbers), fail (with the threshold missed) and not evaluated, as the API judges them."""
    from backend import models
    from backend.services import registry

    tag = uuid.uuid4().hex[:6]
    rt = live_server.runtime
    evals = {"pass": {"n_episodes": 50, "success_rate": 0.96, "torque_stop_rate": 0.0},
             "fail": {"n_episodes": 50, "success_rate": 0.14, "torque_stop_rate": 0.06}, "not_evaluated": None}
    ids = {}
    with rt.sessions() as db:
        for status, ev in evals.items():
            row = models.Model(name=f"gate-{status}-{tag}", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                               config_blob="0" * 64, config={}, metrics={})
            db.add(row)
            db.commit()
            ids[status] = row.id
            if ev is not None:
                registry.add_evaluation(db, row.id, {"seeds": [0], "episode_reward_mean": 1.0, **ev})
    page = signed_in_page
    goto(page, "/ui/models.html")
    for status, mid in ids.items():
        gate = api_json(live_server, "GET", f"/models/{mid}")["gate"]
        assert gate["status"] == status, gate
        cell = page.locator(f"#model-{mid} td.gate")
        expect(cell).to_have_attribute("data-gate", status)
        expect(cell.locator(".pill")).to_have_text(status.replace("_", " "))
    expect(page.locator(f"#model-{ids['pass']} td.gate")).to_contain_text("96.0 % success (≥ 90.0 %)")
    expect(page.locator(f"#model-{ids['pass']}").get_by_role("button", name=f"Deploy gate-pass-{tag}:v1", exact=True)).to_be_visible()
    expect(page.locator(f"#model-{ids['fail']} td.gate .gate-reasons li")).to_have_text(
        ["on phantom 'default': success rate 14.0 % < 90.0 % (CASOG_DEPLOY_MIN_SUCCESS)",
         "on phantom 'default': torque stops in 6.0 % of deliveries > 2.0 % (CASOG_DEPLOY_MAX_TORQUE_STOP_RATE)"])
    fail_row = page.locator(f"#model-{ids['fail']}")
    expect(fail_row.get_by_role("button", name="Deploy with override")).to_be_hidden()  # only after "anyway"
    fail_row.get_by_role("button", name=f"Deploy gate-fail-{tag}:v1 anyway").click()
    expect(fail_row.get_by_label(f"Reason for overriding the gate (gate-fail-{tag}:v1)", exact=True)).to_be_visible()
    expect(fail_row.get_by_role("button", name="Deploy with override")).to_be_visible()
    expect(page.locator(f"#model-{ids['not_evaluated']} td.gate")).to_contain_text("no evaluation in the simulator")
    # the sampled column judges the sampled evaluations alone: none here, so "not evaluated" and its override
    sampled = page.locator(f"#model-{ids['pass']} td.sampled-cell")
    expect(sampled.locator(".gate-sampled")).to_have_attribute("data-gate", "not_evaluated")
    expect(sampled).to_contain_text("no evaluation in the simulator with sampled actions")
    expect(sampled.get_by_role("button", name=f"Deploy gate-pass-{tag}:v1 with sampled actions anyway")).to_be_visible()
    controls = page.locator(f"#model-{ids['pass']} td.controls-cell")  # and so does the per-control column
    expect(controls.locator(".gate-controls")).to_have_attribute("data-gate", "not_evaluated")
    expect(controls).to_contain_text("no evaluation in the simulator with per-control-mode actions")
    expect(controls.get_by_role("button", name=f"Deploy gate-pass-{tag}:v1 with the per-control mode anyway")).to_be_visible()
    page.locator(f"#model-{ids['fail']}").scroll_into_view_if_needed()
    shot(page, "models-gate")


def test_cancel_a_running_job(signed_in_page: Page, live_server) -> None:
    page = signed_in_page
    ds = api_json(live_server, "POST", "/datasets", json={"name": f"cancel-{uuid.uuid4().hex[:6]}",
                                                           "filter": {"operator": "V4"}})
    goto(page, f"/ui/jobs.html?dataset_id={ds['id']}")
    page.get_by_label("Preset").select_option("cpu")  # long enough to be still running when canceled
    page.get_by_label("Preset").press("Enter")  # Enter in a select submits the form too
    expect(page.get_by_role("status")).to_contain_text("queued")
    [job] = [j for j in api_json(live_server, "GET", "/jobs")["items"] if j["dataset_id"] == ds["id"]]
    row = page.locator(f'#jobs tr[data-job-id="{job["id"]}"]')
    row.get_by_role("button", name=f"Cancel job {job['id']}").click()
    expect(row).to_have_attribute("data-status", "canceled", timeout=HANG_BOUND_MS)
    expect(row.get_by_role("button", name=f"Cancel job {job['id']}")).to_have_count(0)
    assert api_json(live_server, "GET", f"/jobs/{job['id']}")["status"] == "canceled"
