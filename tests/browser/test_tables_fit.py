"""At 1366×768, the laptop screen the pages are made for, no table of any page is wider than its box and
no cell cuts its content, on pages filled as a lab fills them: nine models with long names and the
gate's long reasons on every selection, 55 jobs with long dataset names and their models, several
phantoms, and a model's TD errors ranked into regions and states with "Demonstrate here" (issue 32).
The gate's reasons break between words, never inside a setting's name (``CASOG_DEPLOY_MIN_SUCCESS``)."""

from __future__ import annotations

import datetime as dt
import uuid
from collections.abc import Iterator

import pytest
from playwright.sync_api import Page, expect
from sqlalchemy import delete

from backend import models
from backend.schemas.datasets import DatasetCreate
from backend.services import datasets, registry
from casog.sim.phantom import Phantom

EPS = 1  # px: sub-pixel layout rounding
ACTIONS = [0, 0, 1, 0, 2, 0, 0, 3, 0, 5, 0, 0]  # stays inside the vessel from seeds 7–12 (test_demonstrate.py)

# every visible table: its width against its box's, its box's own overflow, and each cell's content
MEASURE = r"""() => {
  const out = [];
  for (const t of document.querySelectorAll("table")) {
    if (!t.offsetParent) continue;  // hidden
    const box = t.parentElement, name = t.id || t.getAttribute("aria-label") || t.className || "table";
    const width = t.getBoundingClientRect().width;
    if (width > box.clientWidth + EPS || t.scrollWidth > t.clientWidth + EPS || box.scrollWidth > box.clientWidth + EPS)
      out.push(`${name}: ${Math.round(width)} px (scrolls ${t.scrollWidth}) in a ${box.clientWidth} px box`
               + ` (box scrolls ${box.scrollWidth})`);
    for (const c of t.querySelectorAll("td, th")) {
      if (c.scrollWidth > c.clientWidth + EPS)
        out.push(`${name}: a cell cuts its content (${c.scrollWidth} > ${c.clientWidth} px): ${c.innerText.replace(/\s+/g, " ").slice(0, 80)}`);
    }
  }
  return out;
}""".replace("EPS", str(EPS))

# each occurrence of a setting's name in the gate's reasons, and where its line breaks fall: a break
# (the next character's line box lower than the one before it) is allowed only after an underscore
NAME_BREAKS = """() => {
  const out = [];
  for (const li of document.querySelectorAll(".gate-reasons li")) {
    const nodes = [], walker = document.createTreeWalker(li, NodeFilter.SHOW_TEXT);
    let text = "";
    for (let n = walker.nextNode(); n; n = walker.nextNode()) { nodes.push([n, text.length]); text += n.data; }
    const top = (i) => {  // the line box of character i of the item's text
      const [n, start] = nodes.filter(([, s]) => s <= i).at(-1);
      const r = document.createRange(); r.setStart(n, i - start); r.setEnd(n, i - start + 1);
      return Math.round(r.getBoundingClientRect().top);
    };
    for (const m of text.matchAll(/CASOG_[A-Z0-9_]+/g)) {
      const breaks = [];
      for (let k = 1; k < m[0].length; k++) if (top(m.index + k) > top(m.index + k - 1)) breaks.push(m[0].slice(0, k));
      out.push([m[0], breaks]);
    }
  }
  return out;
}"""


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


@pytest.fixture(scope="module")
def filled(live_server) -> Iterator[dict]:
    """The shared server filled as a lab's: what the pages show besides the seeded demonstrations."""
    rt, tag = live_server.runtime, uuid.uuid4().hex[:6]
    out = {"tag": tag}
    for seed in (10_001, 10_002, 10_003):  # phantoms with long ids beside the default one
        ph = Phantom.generate(seed).to_json()
        ph["id"] = f"generated-phantom-seed-{seed}-{tag}"
        r = live_server.api("POST", "/phantoms", json={"definition": ph})
        assert r.status_code in (200, 201), r.text
        r = live_server.api("POST", "/teleop/save", json={"phantom_id": ph["id"], "seed": 1, "actions": [0, 0, 0],
                                                          "notes": f"tables-{tag}"})  # a delivery on it
        assert r.status_code == 201, r.text
    with rt.sessions() as db:
        ds = [datasets.create(db, DatasetCreate(name=f"all-volunteers-{i}-long-dataset-name-for-the-pilot-{tag}",
                                                filter={"operator": f"V{i % 7 + 1}"})).id for i in range(3)]
        db.commit()
        now = models.utcnow()
        jobs = []
        for i in range(55):  # finished jobs of every kind, and two running elsewhere (not this server's queue)
            status = "running" if i >= 53 else ("succeeded", "failed", "canceled")[i % 3]
            running = status == "running"
            job = models.TrainingJob(
                algorithm=("casog-no-pretrain", "casog-no-alix", "bcq", "cql")[i % 4], dataset_id=ds[i % 3],
                preset=("paper70", "cpu", "paper")[i % 3], overrides={}, seed=i, metrics=[], status=status,
                stage="training" if running else None, progress=0.4 if running else 1.0,
                current_step=40_000 if running else 90_000, total_steps=90_000, worker="elsewhere:1:test",
                heartbeat_at=now + dt.timedelta(hours=1) if running else now,
                error=("trainer exited with status 1: RuntimeError: CUDA out of memory while allocating the "
                       "replay buffer of 2,518 transitions" if status == "failed" else None),
                created_at=now - dt.timedelta(minutes=60 - i), finished_at=None if running else now)
            db.add(job)
            jobs.append(job)
        db.commit()
        model_ids = []
        succeeded = [j for j in reversed(jobs) if j.status == "succeeded"]  # the newest first: on the first page
        for i in range(9):  # models with long names, from jobs, every selection evaluated and failing the gate
            job = succeeded[i]
            row = models.Model(name=f"casog-no-pretrain-cpu-seed-{i}-{tag}", version=i + 1, algorithm=job.algorithm,
                               job_id=job.id, dataset_id=job.dataset_id, checkpoint_blob="0" * 64,
                               config_blob="1" * 64, config={}, metrics={})
            db.add(row)
            db.commit()
            model_ids.append(row.id)
            for selection in ("greedy", "sampled", "controls"):
                if selection != "greedy" and i % 3 == 0:
                    continue  # some models without these evaluations: "not evaluated" and its override
                registry.add_evaluation(db, row.id, {
                    "seeds": [1, 2, 3], "n_episodes": 150, "selection": selection, "success_rate": 0.143 + i / 100,
                    "torque_stop_rate": 0.067, "episode_reward_mean": -12.5, "episode_reward_std": 31.25,
                    "backward_steps_mean": 23.83, "backward_steps_std": 11.4, "training_hours": 5.52})
        out["models"] = model_ids
    # a model's TD errors over two deliveries of our own: regions and states with "Demonstrate here"
    ids = []
    for seed in (9, 10):  # not test_demonstrate.py's 7 and 8: the same delivery twice on the shared server is a 409
        r = live_server.api("POST", "/teleop/save", json={"phantom_id": "default", "seed": seed, "actions": ACTIONS,
                                                          "notes": f"tables-{tag}"})
        assert r.status_code == 201, r.text
        ids.append(r.json()["episode_id"])
    with rt.sessions() as db:
        m = out["models"][-1]
        da = [0.2] * len(ACTIONS)
        da[5] = -4.0
        registry.store_td_errors(db, m, {f"{ids[0]:06d}-a.npz": da, f"{ids[1]:06d}-b.npz": [1.0] * len(ACTIONS)})
    out["td_model"] = out["models"][-1]
    out["jobs"], out["datasets"] = [j.id for j in jobs], ds
    yield out
    # the rows go again: other tests pick the newest model (with TD errors) and must not see these jobs live
    with rt.sessions() as db:
        ids = out["models"]
        for table in (models.TDError, models.EpisodeTDSummary, models.Evaluation):
            db.execute(delete(table).where(table.model_id.in_(ids)))
        db.execute(delete(models.Model).where(models.Model.id.in_(ids)))
        db.execute(delete(models.TrainingJob).where(models.TrainingJob.id.in_(out["jobs"])))
        db.commit()
        for dataset_id in out["datasets"]:
            datasets.delete(db, dataset_id)


def goto(page: Page, path: str) -> None:
    page.goto(path)
    page.locator("html[data-ready=true]").wait_for(state="attached")


def overflows(page: Page) -> str:
    """What overflows, one line each ("" when everything fits)."""
    return "\n".join(page.evaluate(MEASURE))


def test_the_models_table_fits_with_the_override_form_open(signed_in_page: Page, filled, shot) -> None:
    page = signed_in_page
    goto(page, "/ui/models.html")
    for mid in filled["models"]:
        expect(page.locator(f"#model-{mid}")).to_be_visible()
    shot(page, "tables-models-list")
    assert not (problems := overflows(page)), problems
    names = page.evaluate(NAME_BREAKS)
    assert {name for name, _ in names} >= {"CASOG_DEPLOY_MIN_SUCCESS", "CASOG_DEPLOY_MAX_TORQUE_STOP_RATE"}, names
    mid_word = [(name, b) for name, breaks in names for b in breaks if not b.endswith("_")]
    assert mid_word == [], mid_word  # a name breaks, if at all, after one of its underscores
    # "Deploy anyway…" opens the override form in the row: it fits too, its button whole and on screen
    row = page.locator(f"#model-{filled['models'][1]}")
    name = f"casog-no-pretrain-cpu-seed-1-{filled['tag']}:v2"
    row.get_by_role("button", name=f"Deploy {name} anyway").click()
    expect(row.get_by_label(f"Reason for overriding the gate ({name})", exact=True)).to_be_visible()
    shot(page, "tables-models")
    expect(row.get_by_role("button", name=f"Deploy {name} anyway", include_hidden=True)).to_be_hidden()  # the form replaces it
    deploy = row.get_by_role("button", name="Deploy with override")
    expect(deploy).to_be_visible()
    box = deploy.bounding_box()
    assert box["x"] >= 0 and box["x"] + box["width"] <= page.viewport_size["width"], box
    assert deploy.evaluate("b => b.scrollWidth <= b.clientWidth"), "the button's text is cut"
    assert not (problems := overflows(page)), problems


def test_the_jobs_table_fits_with_models_and_cancel(signed_in_page: Page, filled, shot) -> None:
    page = signed_in_page
    goto(page, "/ui/jobs.html")
    rows = page.locator("#jobs tbody tr")
    expect(rows.first).to_be_visible()
    assert rows.count() >= 20
    shot(page, "tables-jobs")
    expect(page.locator("#jobs").get_by_role("button", name="Cancel").first).to_be_visible()
    expect(page.locator("#jobs tbody").get_by_role("link", name=f"model {filled['models'][0]}", exact=True)).to_be_visible()
    assert not (problems := overflows(page)), problems
    # the list is redrawn every 1.5 s: measure its Cancel buttons in one go
    rights = page.evaluate("""() => [...document.querySelectorAll("#jobs tbody button")]
        .filter((b) => b.textContent === "Cancel").map((b) => b.getBoundingClientRect().right)""")
    assert rights and max(rights) <= page.viewport_size["width"], rights


def test_the_demonstrate_tables_fit(signed_in_page: Page, filled, shot) -> None:
    page = signed_in_page
    goto(page, f"/ui/demonstrate.html?model_id={filled['td_model']}")
    expect(page.locator("#map")).to_have_attribute("data-drawn", f"{filled['td_model']}:default:10")
    expect(page.locator("#regions tbody tr").first.get_by_role("link", name="Demonstrate here")).to_be_visible()
    expect(page.locator("#states tbody tr").first.get_by_role("link", name="Demonstrate here")).to_be_visible()
    shot(page, "tables-demonstrate")
    assert not (problems := overflows(page)), problems
    for link in page.get_by_role("link", name="Demonstrate here").all():
        box = link.bounding_box()
        assert box["x"] + box["width"] <= page.viewport_size["width"], box


@pytest.mark.parametrize("path", ["/ui/datasets.html", "/ui/episodes.html", "/ui/operators.html",
                                  "/ui/phantoms.html"])
def test_the_other_pages_tables_fit(signed_in_page: Page, filled, path: str, shot) -> None:
    page = signed_in_page
    goto(page, path)
    page.wait_for_load_state("networkidle")
    shot(page, f"tables-{path.rsplit('/', 1)[1].removesuffix('.html')}")
    assert not (problems := overflows(page)), problems
