"""People, not tokens (issue 32): an admin invites a person with a role and a sign-in link that is shown
once, stored hashed, signs in once and expires; links and tokens are listed, expired and revoked; a person
signs out everywhere; every record a person makes names them (teleop operator, uploader, span author,
notes, deployer, who overrode the gate); robots' tokens stay bound to their own policy sessions. SQLite and
PostgreSQL."""

from __future__ import annotations

import datetime as dt
from collections.abc import Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from backend import models
from backend.runtime import Runtime
from backend.services import people, tokens
from tests.backend.conftest import make_settings
from tests.backend.fakes import make_episode, npz_bytes
from tests.backend.test_gate import GOOD, model_with

ADMIN = "casog_people_admin_" + "a" * 24


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


@pytest.fixture
def svc(db_url: str, tmp_path: Path) -> Iterator[tuple]:
    """A service that requires tokens; yields (client without a token, runtime)."""
    from fastapi.testclient import TestClient

    from backend.app import create_app

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            yield c, rt
    finally:
        rt.close()


def invite(c, name: str, role: str) -> dict:
    r = c.post("/api/v1/people", json={"name": name, "role": role}, headers=bearer(ADMIN))
    assert r.status_code == 201, r.text
    return r.json()


def sign_in(c, invitation: dict) -> str:
    secret = invitation["url"].split("#invite=", 1)[1]
    r = c.post("/api/v1/auth/redeem", json={"link": secret})
    assert r.status_code == 200, r.text
    return r.json()["token"]


def test_an_invitation_link_is_shown_once_stored_hashed_and_signs_in_once(svc) -> None:
    c, rt = svc
    inv = invite(c, "Ana Volunteer", "volunteer")
    assert inv["person"]["role"] == "volunteer" and inv["person"]["scopes"] == ["read", "upload"]
    secret = inv["url"].split("#invite=", 1)[1]
    assert inv["url"].startswith("/ui/signin.html#invite=casog_") and inv["link"]["token"] == secret
    with rt.sessions() as db:  # only the hash is kept
        row = db.get(models.ApiToken, inv["link"]["id"])
        assert row.token_hash == tokens.hash_token(secret) and secret not in (row.token_hash, row.name)
        assert row.kind == "link" and row.expires_at > dt.datetime.now(dt.UTC)
    listed = c.get("/api/v1/people", headers=bearer(ADMIN)).json()
    assert [p["name"] for p in listed] == ["Ana Volunteer"] and listed[0]["tokens"][0]["token"] is None

    # a link is no bearer token
    r = c.get("/api/v1/auth/whoami", headers=bearer(secret))
    assert r.status_code == 401 and "sign-in link" in r.json()["error"]["message"]
    token = sign_in(c, inv)
    who = c.get("/api/v1/auth/whoami", headers=bearer(token)).json()
    assert (who["name"], who["role"], who["kind"], who["scopes"]) == ("Ana Volunteer", "volunteer", "session",
                                                                      ["read", "upload"])
    again = c.post("/api/v1/auth/redeem", json={"link": secret})
    assert again.status_code == 401 and "used or revoked" in again.json()["error"]["message"]
    assert c.post("/api/v1/auth/redeem", json={"link": "casog_nonsense"}).status_code == 401
    # the role's scopes bound the session: a volunteer cannot train or manage people
    assert c.get("/api/v1/people", headers=bearer(token)).status_code == 403
    assert c.post("/api/v1/datasets", json={"name": "x"}, headers=bearer(token)).status_code == 403


def test_names_are_unique_roles_are_known_and_bad_input_is_a_4xx(svc) -> None:
    c, _ = svc
    invite(c, "Ben", "reviewer")
    r = c.post("/api/v1/people", json={"name": "Ben", "role": "trainer"}, headers=bearer(ADMIN))
    assert r.status_code == 409 and r.json()["error"]["field"] == "name"
    for body in ({"name": "Cy", "role": "wizard"}, {"name": "", "role": "volunteer"},
                 {"name": "x" * 101, "role": "volunteer"}, {"name": "a\nb", "role": "volunteer"}):
        assert c.post("/api/v1/people", json=body, headers=bearer(ADMIN)).status_code == 422, body
    assert c.post("/api/v1/people", json={"name": "Dee", "role": "volunteer"}).status_code == 401
    assert [p["name"] for p in c.get("/api/v1/people", headers=bearer(ADMIN)).json()] == ["Ben"]
    assert c.post("/api/v1/people/999/links", headers=bearer(ADMIN)).status_code == 404


def test_expired_links_and_tokens_are_refused_and_listed_as_such(svc) -> None:
    c, rt = svc
    inv = invite(c, "Eve", "trainer")
    r = c.post(f"/api/v1/tokens/{inv['link']['id']}/expire", headers=bearer(ADMIN))
    assert r.status_code == 200 and r.json()["state"] == "expired"
    r = c.post("/api/v1/auth/redeem", json={"link": inv["link"]["token"]})
    assert r.status_code == 401 and "expired" in r.json()["error"]["message"]
    assert inv["link"]["id"] not in [t["id"] for t in c.get("/api/v1/tokens", headers=bearer(ADMIN)).json()]
    everything = {t["id"]: t for t in c.get("/api/v1/tokens", params={"all": True}, headers=bearer(ADMIN)).json()}
    assert everything[inv["link"]["id"]]["state"] == "expired" and everything[inv["link"]["id"]]["person"] == "Eve"

    # a new link; its session expires on its own clock
    link = c.post(f"/api/v1/people/{inv['person']['id']}/links", headers=bearer(ADMIN)).json()
    token = sign_in(c, link)
    with rt.sessions() as db:
        row = tokens.authenticate(db, token)
        row.expires_at = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=1)
        db.commit()
    r = c.get("/api/v1/auth/whoami", headers=bearer(token))
    assert r.status_code == 401 and "expired" in r.json()["error"]["message"]


def test_sign_out_everywhere_revokes_the_persons_sessions_tokens_and_links_only(svc) -> None:
    c, _ = svc
    fay, gus = invite(c, "Fay", "deployer"), invite(c, "Gus", "volunteer")
    fay_tab1, gus_tab = sign_in(c, fay), sign_in(c, gus)
    fay_tab2 = sign_in(c, c.post(f"/api/v1/people/{fay['person']['id']}/links", headers=bearer(ADMIN)).json())
    unused = c.post(f"/api/v1/people/{fay['person']['id']}/links", headers=bearer(ADMIN)).json()
    script = c.post(f"/api/v1/people/{fay['person']['id']}/tokens", json={"name": "fay-script"},
                    headers=bearer(ADMIN)).json()
    assert script["kind"] == "token" and script["scopes"] == ["deploy", "read", "train", "upload"]
    r = c.post("/api/v1/auth/sign-out-everywhere", headers=bearer(fay_tab1))
    assert r.status_code == 200 and r.json()["revoked"] == 4  # two sessions, an unused link, a token
    for t in (fay_tab1, fay_tab2, script["token"]):
        assert c.get("/api/v1/auth/whoami", headers=bearer(t)).status_code == 401
    assert c.post("/api/v1/auth/redeem", json={"link": unused["link"]["token"]}).status_code == 401
    assert c.get("/api/v1/auth/whoami", headers=bearer(gus_tab)).json()["name"] == "Gus"
    # signing out ends a browser session on the server; an API token is left alone
    gus_tab2 = sign_in(c, c.post(f"/api/v1/people/{gus['person']['id']}/links", headers=bearer(ADMIN)).json())
    assert c.post("/api/v1/auth/sign-out", headers=bearer(gus_tab2)).status_code == 204
    assert c.get("/api/v1/auth/whoami", headers=bearer(gus_tab2)).status_code == 401
    assert c.post("/api/v1/auth/sign-out", headers=bearer(ADMIN)).status_code == 204
    assert c.get("/api/v1/auth/whoami", headers=bearer(ADMIN)).status_code == 200
    # a token of no person has nobody to sign out
    r = c.post("/api/v1/auth/sign-out-everywhere", headers=bearer(ADMIN))
    assert r.status_code == 422 and c.get("/api/v1/auth/whoami", headers=bearer(ADMIN)).status_code == 200
    # an admin signs Gus out
    assert c.post(f"/api/v1/people/{gus['person']['id']}/sign-out", headers=bearer(ADMIN)).json()["revoked"] == 1
    assert c.get("/api/v1/auth/whoami", headers=bearer(gus_tab)).status_code == 401


def test_every_record_names_the_person_who_made_it(svc, tmp_path: Path) -> None:
    c, rt = svc
    vol = sign_in(c, invite(c, "Hana Operator", "volunteer"))
    dep = sign_in(c, invite(c, "Dr. Ito", "deployer"))

    # the operator of a teleop demonstration
    r = c.post("/api/v1/teleop/save", json={"phantom_id": "default", "seed": 0, "actions": [0, 0, 0]},
               headers=bearer(vol))
    assert r.status_code == 201, r.text
    assert r.json()["operator"] == "Hana Operator"
    teleop_session = c.get(f"/api/v1/sessions/{r.json()['session_id']}", headers=bearer(vol)).json()
    assert teleop_session["uploaded_by"] == "Hana Operator"
    episode_id = r.json()["episode_id"]
    # a person may not demonstrate as someone else
    r = c.post("/api/v1/teleop/save", json={"phantom_id": "default", "seed": 1, "actions": [0],
                                            "operator_id": "Dr. Ito"}, headers=bearer(vol))
    assert r.status_code == 422 and r.json()["error"]["field"] == "operator_id"

    # who uploaded a session
    ep = make_episode([0, 5, 0], operator="v-7", seed=3, name="v7_01")
    r = c.post("/api/v1/sessions", data={"metadata": '{"robot": "bench-1"}'},
               files=[("files", ("v7_01.npz", npz_bytes(ep), "application/octet-stream"))], headers=bearer(vol))
    assert r.status_code == 201, r.text
    assert r.json()["uploaded_by"] == "Hana Operator" and r.json()["operator"]["anon_id"] == "v-7"
    upload_id = r.json()["id"]

    # "just my upload": the episode filter (and a dataset's) by robot and by session
    assert c.get("/api/v1/episodes", params={"robot": "bench-1"}, headers=bearer(vol)).json()["total"] == 1
    assert c.get("/api/v1/episodes", params={"robot": "bench-2"}, headers=bearer(vol)).json()["total"] == 0
    for f in ({"robot": "bench-1"}, {"session_id": upload_id, "operator": "v-7", "phantom": "default"}):
        r = c.post("/api/v1/datasets", json={"name": f"mine-{len(f)}", "filter": f}, headers=bearer(dep))
        assert r.status_code == 201 and r.json()["episode_ids"] == r.json()["episode_ids"][:1], r.text
        assert r.json()["n_episodes"] == 1 and r.json()["filter"] == {**r.json()["filter"], **f}
    assert c.get("/api/v1/episodes", params={"robot": "x" * 201}, headers=bearer(vol)).status_code == 422

    # a span and a note by the reviewer
    r = c.post(f"/api/v1/episodes/{episode_id}/spans", json={"t_start": 0, "t_end": 1, "label": "tip-lost"},
               headers=bearer(dep))
    assert r.status_code == 201 and r.json()["author"] == "Dr. Ito"
    r = c.patch(f"/api/v1/episodes/{episode_id}", json={"notes": "slow start"}, headers=bearer(dep))
    assert r.status_code == 200 and r.json()["notes_by"] == "Dr. Ito"

    # the deployer, and who overrode the gate
    ito = people_id(rt, "Dr. Ito")
    good = model_with(rt, tmp_path, GOOD)
    r = c.post("/api/v1/deployments", json={"model_id": good}, headers=bearer(dep))
    assert r.status_code == 201 and (r.json()["deployed_by"], r.json()["override_by"]) == ("Dr. Ito", None)
    weak = model_with(rt, tmp_path, None, name="bc")
    r = c.post("/api/v1/deployments", json={"model_id": weak, "override_reason": "bench test"}, headers=bearer(dep))
    assert r.status_code == 201 and (r.json()["deployed_by"], r.json()["override_by"]) == ("Dr. Ito", "Dr. Ito")
    with rt.sessions() as db:
        rows = list(db.scalars(select(models.Deployment).order_by(models.Deployment.id)))
        assert [(d.deployed_by_person_id, d.override_person_id) for d in rows] == [(ito, None), (ito, ito)]
        span = db.scalar(select(models.EpisodeSpan))
        assert (span.author, span.author_person_id) == ("Dr. Ito", ito)
        hana = people_id(rt, "Hana Operator")
        assert sorted(s.uploaded_by_person_id for s in db.scalars(select(models.DemoSession))) == [hana, hana]
        assert db.get(models.Episode, episode_id).notes_by_person_id == ito


def people_id(rt: Runtime, name: str) -> int:
    with rt.sessions() as db:
        return people.by_name(db, name).id


def test_a_robot_token_is_bound_to_its_own_policy_sessions(svc, tmp_path: Path) -> None:
    c, rt = svc
    r = c.post("/api/v1/deployments", json={"model_id": model_with(rt, tmp_path, GOOD)}, headers=bearer(ADMIN))
    assert r.status_code == 201, r.text
    inv = invite(c, "bench robot", "robot")
    robot = inv["person"]["id"]
    assert (inv["url"], inv["link"]) == (None, None)  # robots get tokens, not browser sign-ins
    r = c.post(f"/api/v1/people/{robot}/links", headers=bearer(ADMIN))
    assert r.status_code == 422 and "API tokens" in r.json()["error"]["message"]
    t1 = c.post(f"/api/v1/people/{robot}/tokens", json={"name": "bridge-1"}, headers=bearer(ADMIN)).json()
    t2 = c.post(f"/api/v1/people/{robot}/tokens", json={"name": "bridge-2"}, headers=bearer(ADMIN)).json()
    assert t1["scopes"] == ["robot"]
    r = c.post("/api/v1/policy/sessions", json={}, headers=bearer(t1["token"]))
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert c.get(f"/api/v1/policy/sessions/{sid}", headers=bearer(t1["token"])).status_code == 200
    assert c.get(f"/api/v1/policy/sessions/{sid}", headers=bearer(t2["token"])).status_code in (403, 404)
    assert c.get("/api/v1/episodes", headers=bearer(t1["token"])).status_code == 403  # a robot reads nothing else


def test_casog_token_create_list_revoke(db_url: str, tmp_path: Path, monkeypatch) -> None:
    """The CLI on the service's database: create prints a link that signs in, list shows it, revoke ends it."""
    import re

    from fastapi.testclient import TestClient
    from typer.testing import CliRunner

    from backend.app import create_app
    from casog.cli import app as casog_app

    monkeypatch.setenv("CASOG_DATABASE_URL", db_url)
    monkeypatch.setenv("CASOG_DATA_DIR", str(tmp_path / "data"))
    cli = CliRunner()
    out = cli.invoke(casog_app, ["token", "create", "Iris", "--role", "reviewer", "--url", "http://lab:8000/"])
    assert out.exit_code == 0, out.output
    secret = re.search(r"^http://lab:8000/ui/signin\.html#invite=(casog_\S+)$", out.output, re.M).group(1)
    out = cli.invoke(casog_app, ["token", "create", "Iris", "--role", "admin"])
    assert out.exit_code == 1 and "exists with the role 'reviewer'" in out.output
    assert cli.invoke(casog_app, ["token", "create", "Nobody"]).exit_code == 1
    out = cli.invoke(casog_app, ["token", "create", "bench", "--role", "robot", "--api-token", "bridge-1"])
    assert out.exit_code == 0, out.output
    robot = out.output.strip().splitlines()[-1]
    listed = cli.invoke(casog_app, ["token", "list"]).output
    assert re.search(r"link\s+Iris\s+reviewer\s+live", listed) and re.search(r"token\s+bench\s+robot\s+live", listed)
    assert secret not in listed and robot not in listed

    rt = Runtime(make_settings(db_url, tmp_path, environment="test", require_auth=True, admin_token=ADMIN))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            token = c.post("/api/v1/auth/redeem", json={"link": secret}).json()["token"]
            assert c.get("/api/v1/auth/whoami", headers=bearer(token)).json()["name"] == "Iris"
            out = cli.invoke(casog_app, ["token", "revoke", "--person", "Iris"])
            assert out.exit_code == 0 and "2 revoked" not in out.output and "1 revoked" in out.output, out.output
            assert c.get("/api/v1/auth/whoami", headers=bearer(token)).status_code == 401
            rid = next(int(ln.split()[0]) for ln in cli.invoke(casog_app, ["token", "list"]).output.splitlines()
                       if " bench " in ln)
            assert cli.invoke(casog_app, ["token", "revoke", str(rid)]).exit_code == 0
            assert c.get("/api/v1/auth/whoami", headers=bearer(robot)).status_code == 401
    finally:
        rt.close()
    assert cli.invoke(casog_app, ["token", "revoke", "9999"]).exit_code == 1
    out = cli.invoke(casog_app, ["token", "create", "Iris"])  # a new link for her
    link_id = int(re.search(r"sign-in link \(token (\d+)\)", out.output).group(1))
    assert "expired link" in cli.invoke(casog_app, ["token", "revoke", str(link_id), "--expire"]).output
    assert re.search(rf"^\s*{link_id}\s+link\s+Iris\s+reviewer\s+expired", cli.invoke(
        casog_app, ["token", "list", "--all"]).output, re.M)
    assert "revoked" in cli.invoke(casog_app, ["token", "list", "--all"]).output
