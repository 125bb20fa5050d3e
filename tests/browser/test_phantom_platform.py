"""Phantoms as first-class on the platform (issue 29 D), in real headless Chromium: the operators page's
per-operator, per-phantom figures, and the whole path a new user takes — register a phantom from a mask
image, demonstrate on it, train on those demonstrations, and read the model's success on that phantom."""

from __future__ import annotations

import re
import uuid

import cv2
import numpy as np
from playwright.sync_api import expect

from casog.sim.phantom import Phantom
from tests.backend.conftest import FAKE_TRAINER
from tests.waiting import wait_until


def _click_pixel(page, x: float, y: float) -> None:
    """Click the Phantoms page's canvas where the mask's pixel (x, y) is drawn (the mask is 140 px wide)."""
    box = page.locator("#pick-canvas").bounding_box()
    scale = box["width"] / 140
    page.mouse.click(box["x"] + (x + 0.5) * scale, box["y"] + (y + 0.5) * scale)


def test_operators_page_gives_each_operators_figures_on_each_phantom(signed_in_page, live_server) -> None:
    page = signed_in_page
    tag = uuid.uuid4().hex[:6]
    ph = Phantom.generate(6)
    r = live_server.api("POST", "/phantoms", json={"definition": ph.to_json()})
    assert r.status_code in (200, 201), r.text
    r = live_server.api("POST", "/tokens", json={"name": f"op-{tag}", "scopes": ["read", "upload"]})
    assert r.status_code == 201, r.text
    operator = {"Authorization": f"Bearer {r.json()['token']}"}
    for seed, actions in ((1, [0, 0, 0]), (2, [0, 0, 0, 0, 0])):  # two demonstrations of one new operator there
        r = live_server.api("POST", "/teleop/save", json={"phantom_id": ph.id, "seed": seed, "actions": actions},
                            headers=operator)
        assert r.status_code == 201, r.text
    del page.casog_errors[:]
    page.goto("/ui/operators.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    st = live_server.api("GET", "/operators/stats", params={"kind": "demonstration"}).json()
    rows = page.locator("#by-operator-phantom tbody tr")
    expect(rows).to_have_count(len(st["by_phantom"]))
    assert {(r["operator"], r["phantom"]) for r in st["by_phantom"]} >= {(f"op-{tag}", ph.id), ("V1", "default")}
    mine = page.locator(f'#by-operator-phantom tr[data-operator="op-{tag}"][data-phantom="{ph.id}"] td')
    expect(mine.nth(1)).to_have_text("2")  # episodes
    expect(mine.nth(2)).to_have_text(re.compile(r"^0/2 "))
    expect(mine.nth(3)).to_have_text("4.0")  # mean steps: (3 + 5) / 2
    v1 = next(r for r in st["by_phantom"] if (r["operator"], r["phantom"]) == ("V1", "default"))
    cells = page.locator('#by-operator-phantom tr[data-operator="V1"][data-phantom="default"] td')
    expect(cells.nth(2)).to_have_text(re.compile(f"^{v1['successes']}/{v1['episodes']} "))
    expect(cells.nth(3)).to_have_text(f"{v1['mean_steps']:.1f}")
    # the filters narrow it: one operator's rows only
    page.locator("#f-phantom").select_option(ph.id)
    page.get_by_role("button", name="Update").click()
    expect(rows).to_have_count(1)
    expect(page.locator(f'#by-operator-phantom tr[data-operator="op-{tag}"]')).to_be_visible()
    assert page.casog_errors == []


def test_a_new_user_trains_on_a_mask_phantom_and_sees_the_models_success_there(
        page, live_server, tmp_path, monkeypatch, shot) -> None:
    """Done when (issue 29 D): the pages from the Phantoms page to the models page. The job runs the fake
    trainer (for speed); what the worker evaluates — the job's dataset folder, exported with the mask
    phantom and read back by the library (`casog eval --phantoms-from`) — is the service's own plumbing."""
    tag = uuid.uuid4().hex[:6]
    pid = f"bench-{tag}"
    r = live_server.api("POST", "/tokens", json={"name": f"new-user-{tag}", "scopes": ["read", "upload", "train"]})
    assert r.status_code == 201, r.text
    token = r.json()["token"]
    monkeypatch.setattr(live_server.runtime.settings, "trainer_command", FAKE_TRAINER)
    monkeypatch.setenv("FAKE_TRAINER_SLEEP", "0.01")

    page.goto("/ui/signin.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    page.get_by_label("API token").fill(token)
    page.get_by_role("button", name="Sign in").click()
    page.locator("#who-name").filter(has_text=f"new-user-{tag}").wait_for()
    del page.casog_errors[:]  # the sign-in page's own (its 401 probe before the token is kept)

    # 1. the Phantoms page: a mask image, its inlet and target clicked on the drawn centreline
    mask_file = tmp_path / "lab-mask.png"
    cv2.imwrite(str(mask_file), Phantom.default().vessel_mask.astype(np.uint8) * 255)
    page.goto("/ui/phantoms.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    page.locator("#f-image").set_input_files(str(mask_file))
    expect(page.locator("#pick")).to_be_visible()
    _click_pixel(page, 70, 139)
    expect(page.locator("#outset-xy")).to_have_text("(70, 139)")
    _click_pixel(page, 33, 31)
    expect(page.locator("#target-xy")).to_have_text("(33, 31)")
    page.locator("#f-id").fill(pid)
    page.get_by_role("button", name="Register").click()
    expect(page.locator(f"article[data-phantom={pid}]")).to_be_visible()

    # 2. teleop on it: two demonstrations, saved
    episodes = []
    for seed in (4, 5):
        page.goto(f"/ui/teleop.html?phantom={pid}&seed={seed}")
        page.locator("body[data-ready='true']").wait_for()
        expect(page.locator("#phantom")).to_have_value(pid)
        page.get_by_role("button", name="Start").click()
        expect(page.locator("#step")).to_have_text("0")
        for _ in range(4):
            page.keyboard.press("ArrowUp")
        page.locator("body[data-pending='0']").wait_for()
        expect(page.locator("#step")).to_have_text("4")
        page.get_by_role("button", name="Save").click()
        expect(page.locator("#saved")).to_contain_text("Saved")
        episodes.append(int(page.locator("#saved").get_attribute("data-episode-id")))
    for e in episodes:
        assert live_server.api("GET", f"/episodes/{e}").json()["phantom_id"] == pid

    # 3. a dataset of those episodes, and a training job on it from the jobs page
    headers = {"Authorization": f"Bearer {token}"}
    r = live_server.api("POST", "/datasets", json={"name": f"on {pid}", "episode_ids": episodes}, headers=headers)
    assert r.status_code == 201, r.text
    ds = r.json()
    page.goto(f"/ui/jobs.html?dataset_id={ds['id']}")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.get_by_label("Dataset")).to_have_value(str(ds["id"]))
    page.get_by_label("Algorithm").select_option("casog")
    page.get_by_label("Preset").select_option("smoke")
    page.get_by_label("Overrides (JSON, optional)").fill('{"pretrain_steps": 2, "rl_steps": 2}')
    page.get_by_role("button", name="Start job").click()
    expect(page.get_by_role("status")).to_contain_text("queued")
    [job] = [j for j in live_server.api("GET", "/jobs").json()["items"] if j["dataset_id"] == ds["id"]]

    def finished():
        j = live_server.api("GET", f"/jobs/{job['id']}").json()
        return j if j["status"] not in ("queued", "running") else None

    job = wait_until(f"job {job['id']}", finished, every=0.2)
    assert job["status"] == "succeeded", job
    model = live_server.api("GET", f"/models/{job['model_id']}").json()
    [seen] = [e for e in model["evaluations"] if e["phantom_set"] == "seen" and e["selection"] == "greedy"]
    assert seen["phantoms"] == [pid] and [f["phantom"] for f in seen["per_phantom"]] == [pid]
    assert model["gate"]["phantoms"] == [pid]

    # 4. the models page: the model's success on that phantom
    page.goto("/ui/models.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    row = page.locator(f"#model-{model['id']}")
    expect(row).to_contain_text(ds["name"])
    expect(row.locator("[data-phantom-set=seen]")).to_have_text(f"seen {100 * seen['success_rate']:.0f} %")
    expect(row.locator(f".phantom-figure[data-phantom={pid}]")).to_have_text(
        f"{pid} {100 * seen['per_phantom'][0]['success_rate']:.0f} %")
    expect(row.locator("td.gate")).to_contain_text(f"success on {pid}")
    shot(page, "models-mask-phantom")
    assert page.casog_errors == []


def test_models_page_deploys_for_the_ticked_phantoms(signed_in_page, live_server) -> None:
    """"Deploy for": ticking a phantom judges every model's gate there (as GET /models?phantoms= does), keeps
    the choice in the page's address, and the deployment the page sends names the ticked phantoms."""
    import json

    from backend import models
    from backend.services import registry

    tag = uuid.uuid4().hex[:6]
    ph = Phantom.generate(7)
    r = live_server.api("POST", "/phantoms", json={"definition": ph.to_json()})
    assert r.status_code in (200, 201), r.text
    with live_server.runtime.sessions() as db:
        row = models.Model(name=f"for-{tag}", version=1, algorithm="casog", checkpoint_blob="0" * 64,
                           config_blob="0" * 64, config={}, metrics={})
        db.add(row)
        db.commit()
        mid = row.id
        registry.add_evaluation(db, mid, {"n_episodes": 50, "seeds": [0], "success_rate": 0.96,
                                          "torque_stop_rate": 0.0, "episode_reward_mean": 1.0})
    page = signed_in_page
    del page.casog_errors[:]  # the sign-in page's own (its 401 probe before the token is kept)
    page.goto("/ui/models.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    gate = page.locator(f"#model-{mid} td.gate")
    expect(gate).to_have_attribute("data-gate", "pass")  # its own phantoms: the default one
    page.locator("#deploy-phantoms").get_by_label(ph.id, exact=True).check()
    expect(gate).to_have_attribute("data-gate", "not_evaluated")
    expect(gate).to_contain_text(f"no evaluation in the simulator on phantom '{ph.id}'")
    assert re.search(rf"[?&]phantoms={ph.id}(&|$)", page.url), page.url
    api_gate = live_server.api("GET", f"/models/{mid}", params={"phantoms": ph.id}).json()["gate"]
    assert api_gate["status"] == "not_evaluated" and api_gate["phantoms"] == [ph.id]

    sent = []

    def answer(route):  # the deployment as the server would record it (loading this stub model would fail)
        body = json.loads(route.request.post_data)
        sent.append(body)
        route.fulfill(status=201, content_type="application/json", body=json.dumps({
            "id": 1, "model_id": mid, "model_name": f"for-{tag}", "model_version": 1, "created_at": "2026-12-22T10:00:00",
            "gate": "overridden", "override_by": "admin", "override_reason": body.get("override_reason"),
            "selection": "greedy", "phantoms": body.get("phantoms", []), "deployed_by": "admin"}))

    page.route("**/api/v1/deployments", lambda route: answer(route) if route.request.method == "POST" else route.continue_())
    row = page.locator(f"#model-{mid}")
    row.locator("td.deploy-cell").get_by_role("button", name=f"Deploy for-{tag}:v1 anyway").click()
    row.locator("td.deploy-cell").get_by_label(f"Reason for overriding the gate (for-{tag}:v1)", exact=True).fill("bench run")
    row.locator("td.deploy-cell").get_by_role("button", name="Deploy with override").click()
    expect(page.locator("#notice-banner")).to_contain_text(f"for {ph.id}")
    assert sent == [{"model_id": mid, "selection": "greedy", "phantoms": [ph.id], "override_reason": "bench run"}]
    # reloaded from its address, the page keeps the choice
    page.unroute("**/api/v1/deployments")
    page.reload()
    page.locator("html[data-ready=true]").wait_for(state="attached")
    expect(page.locator("#deploy-phantoms").get_by_label(ph.id, exact=True)).to_be_checked()
    expect(gate).to_have_attribute("data-gate", "not_evaluated")
    assert page.casog_errors == []
