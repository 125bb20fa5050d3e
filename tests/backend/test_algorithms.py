"""One source for each vocabulary (issue 12, item 3): the algorithms and presets a job may name are the
library's (``GET /api/v1/algorithms``, the schema's enums), and an episode's statistics are counted by
``casog.data.stats.episode_stats``."""

from __future__ import annotations

import pytest

from casog.data.stats import episode_stats
from casog.train import ALGOS, PRESETS, make_config
from tests.backend.fakes import make_episode, upload


def test_the_catalog_is_the_librarys(client) -> None:
    r = client.get("/api/v1/algorithms")
    assert r.status_code == 200, r.text
    body = r.json()
    assert [a["name"] for a in body["algorithms"]] == list(ALGOS)
    assert [p["name"] for p in body["presets"]] == list(PRESETS)
    for p in body["presets"]:
        cfg = make_config("casog", p["name"])
        assert (p["pretrain_steps"], p["rl_steps"], p["batch_size"]) == (cfg.pretrain_steps, cfg.rl_steps,
                                                                        cfg.batch_size)
        assert p["overrides"] == PRESETS[p["name"]]
    by_name = {a["name"]: a for a in body["algorithms"]}
    assert by_name["casog"]["description"].startswith("CASOG (paper, Algorithm 1): imitation pretraining")
    assert by_name["cql"]["description"].endswith("on CASOG's encoder.")  # "et al." does not end it
    assert by_name["casog-no-per"]["family"] == "casog"
    assert by_name["casog-no-per"]["description"].startswith("Ablation of casog: per=False ")
    assert "pretrain_steps=0, rl_steps=90000" in by_name["casog-no-pretrain"]["description"]
    assert all("\n" not in a["description"] and a["description"] for a in body["algorithms"])
    assert (body["default_algorithm"], body["default_preset"]) == ("casog", "smoke")


def test_the_schema_lists_the_librarys_values_as_enums(client) -> None:
    spec = client.get("/openapi.json").json()
    job = spec["components"]["schemas"]["JobCreate"]["properties"]
    assert job["algorithm"]["enum"] == list(ALGOS)
    assert job["preset"]["enum"] == list(PRESETS)
    assert "get" in spec["paths"]["/api/v1/algorithms"]


@pytest.mark.parametrize(("field", "value"), [("algorithm", "dqn"), ("algorithm", "CASOG"), ("preset", "huge")])
def test_a_job_naming_what_the_library_does_not_know_is_a_422(client, field: str, value: str) -> None:
    body = {"algorithm": "casog", "dataset_id": 1, "preset": "smoke", field: value}
    r = client.post("/api/v1/jobs", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == f"body.{field}"


def test_an_uploaded_episodes_statistics_are_the_librarys(client) -> None:
    # 0 forward, 1/3 slow and 2/4 fast rotations forward, 5 backward, 7/9 fast rotations backward, 6 slow
    ep = make_episode([0, 1, 2, 3, 4, 5, 7, 9, 6, 2, 0], name="stats")
    [episode_id] = upload(client, [ep])["episode_ids"]
    served = client.get(f"/api/v1/episodes/{episode_id}").json()
    s = episode_stats(ep)
    assert (s.backward_steps, s.fast_rotations, s.slow_rotations) == (4, 5, 3)  # the fixture is not trivial
    assert (served["backward_steps"], served["high_speed_rotations"], served["low_speed_rotations"]) == (
        s.backward_steps, s.fast_rotations, s.slow_rotations)
