"""The datasets page imports a LeRobot or Minari dataset through POST /imports: a zip, an optional mapping
file, the upload's progress, and the server's refusal shown as it says it."""

from __future__ import annotations

import json
import uuid
import zipfile
from collections.abc import Iterator

import numpy as np
import pytest
from playwright.sync_api import Page, expect

from tests.outside_data import rollouts, write_lerobot_v3


@pytest.fixture(autouse=True)
def no_script_errors(page: Page) -> Iterator[None]:
    yield
    thrown = [e for e in page.casog_errors if e.startswith("page error")]
    assert not thrown, thrown


def test_import_an_outside_lerobot_dataset_from_the_datasets_page(signed_in_page: Page, live_server, tmp_path,
                                                                  shot) -> None:
    pytest.importorskip("pyarrow", reason="the interchange extra")
    page = signed_in_page
    eps = rollouts(2, seed=9, steps=6)
    for ep in eps:
        ep["rgb"] = np.zeros((len(ep["obs"]), 140, 140, 3), np.uint8)
    folder = write_lerobot_v3(tmp_path / "lab", eps)
    archive = tmp_path / "lab.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(folder).as_posix())
    operator = f"lab-{uuid.uuid4().hex[:6]}"
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps({"phantom": "default", "wire": {"key": "observation.images.wire", "channel": 0},
                                   "operator_id": operator}))
    page.goto("/ui/datasets.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    status = page.locator("#import-status")

    # without the mapping: refused, and the page says what the server said (how to make it fit)
    page.get_by_label("Format", exact=True).select_option("lerobot")
    page.get_by_label("Dataset (.zip)").set_input_files(str(archive))
    page.get_by_role("button", name="Import", exact=True).click()
    expect(status).to_have_attribute("data-state", "error")
    expect(status).to_contain_text("Not imported: ")
    expect(status).to_contain_text("needs a mapping")
    expect(status).to_contain_text("field mapping")

    # with it: one session of two episodes, credited to the mapping's operator
    page.get_by_label("Dataset (.zip)").set_input_files(str(archive))
    page.get_by_label("Mapping (optional, .json)").set_input_files(str(mapping))
    page.get_by_label("Notes (optional)").fill("from the page")
    page.get_by_role("button", name="Import", exact=True).click()
    expect(status).to_have_attribute("data-state", "done")
    expect(status).to_contain_text(f"Imported session {status.get_attribute('data-session')}, 2 episodes")
    expect(status).to_contain_text(f"operator {operator}")
    shot(page, "datasets-import")
    bar = page.locator("#import-progress")
    assert bar.evaluate("b => b.value === b.max && b.max > 0")  # the upload's progress reached its end
    session_id = int(status.get_attribute("data-session"))
    r = live_server.api("GET", f"/sessions/{session_id}")
    assert r.status_code == 200 and r.json()["operator"]["anon_id"] == operator
    assert r.json()["notes"] == "from the page" and len(r.json()["episode_ids"]) == 2
    # a bad mapping file: the key at fault, as the server names it
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"phantom": "default", "wire": "observation.images.wire", "colour": "red"}))
    page.get_by_label("Dataset (.zip)").set_input_files(str(archive))
    page.get_by_label("Mapping (optional, .json)").set_input_files(str(bad))
    page.get_by_role("button", name="Import", exact=True).click()
    expect(status).to_have_attribute("data-state", "error")
    expect(status).to_contain_text("colour: unknown key")
