"""Hostile parameters answer 4xx, never 5xx, and every code a route answers is in its OpenAPI schema
(issue 10, point 5; schemathesis found these): ids, offsets and limits out of range, bad base64,
shapes that would allocate gigabytes, names that would break a header, and a database that does not
exist at start (point 8). On SQLite and PostgreSQL wherever storage is reached."""

from __future__ import annotations

import base64
import os
import subprocess
import sys
from email.message import Message
from email.utils import collapse_rfc2231_value
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy.engine import make_url

from backend.api.params import MAX_PAGE, content_disposition
from backend.db import DatabaseUnavailable, check_reachable, make_engine
from backend.errors import API_ROUTE
from backend.schemas.common import MAX_ID
from casog.sim.phantom import Phantom
from tests.backend.conftest import PG_ADMIN_URL
from tests.backend.fakes import make_episode, upload

ROOT = Path(__file__).resolve().parents[2]
TOO_BIG = "99999999999999999999"  # > 2^64: overflowed SQLite's driver (500) before


_SCHEMAS: dict[tuple, dict] = {}


def schema(client) -> dict:
    """The app's OpenAPI schema, built once per set of routes (0.6 s each; every test has its own app, the
    same routes: what the schema documents does not depend on a test's settings)."""
    key = tuple(sorted((getattr(r, "path", ""), tuple(sorted(getattr(r, "methods", None) or ()))) for r in client.app.routes))
    if key not in _SCHEMAS:
        _SCHEMAS[key] = client.app.openapi()
    return _SCHEMAS[key]


def documented(client, method: str, path: str) -> set[int]:
    """The status codes the app's OpenAPI schema declares for ``method path`` (a template path)."""
    op = schema(client)["paths"][path][method.lower()]
    return {int(c) for c in op["responses"]}


def check(client, r, path: str, *expected: int) -> None:
    """``r`` answered one of ``expected``, and the schema documents what it answered."""
    assert r.status_code in expected, (r.status_code, r.text)
    assert r.status_code in documented(client, r.request.method, path), (path, r.status_code)


@pytest.fixture
def seeded(client) -> dict:
    return upload(client, [make_episode([0, 0, 1], seed=1, name="ép 1;x"), make_episode([0, 2], seed=2)])


# ----------------------------------------------------------------------------- ids, offsets, limits
ID_ROUTES = [
    ("GET", "/api/v1/episodes/{id}", "/api/v1/episodes/{episode_id}"),
    ("GET", "/api/v1/episodes/{id}/td-models", "/api/v1/episodes/{episode_id}/td-models"),
    ("GET", "/api/v1/episodes/{id}/arrays.npz", "/api/v1/episodes/{episode_id}/arrays.npz"),
    ("GET", "/api/v1/episodes/{id}/frames/0.png", "/api/v1/episodes/{episode_id}/frames/{t}.png"),
    ("GET", "/api/v1/datasets/{id}", "/api/v1/datasets/{dataset_id}"),
    ("GET", "/api/v1/datasets/{id}/export.zip", "/api/v1/datasets/{dataset_id}/export.zip"),
    ("DELETE", "/api/v1/datasets/{id}", "/api/v1/datasets/{dataset_id}"),
    ("POST", "/api/v1/datasets/{id}/freeze", "/api/v1/datasets/{dataset_id}/freeze"),
    ("GET", "/api/v1/jobs/{id}", "/api/v1/jobs/{job_id}"),
    ("POST", "/api/v1/jobs/{id}/cancel", "/api/v1/jobs/{job_id}/cancel"),
    ("GET", "/api/v1/models/{id}", "/api/v1/models/{model_id}"),
    ("GET", "/api/v1/models/{id}/checkpoint.safetensors", "/api/v1/models/{model_id}/checkpoint.safetensors"),
    ("GET", "/api/v1/sessions/{id}", "/api/v1/sessions/{session_id}"),
    ("DELETE", "/api/v1/tokens/{id}", "/api/v1/tokens/{token_id}"),
    ("GET", "/api/v1/viewer/link?episode_id={id}", "/api/v1/viewer/link"),
]


@pytest.mark.parametrize(("method", "url", "path"), ID_ROUTES, ids=[f"{m} {p}" for m, _, p in ID_ROUTES])
def test_ids_out_of_range_are_422_and_the_largest_is_a_404(client, method: str, url: str, path: str) -> None:
    for bad in (TOO_BIG, str(MAX_ID + 1), "0", "-1", "1.5"):
        r = client.request(method, url.replace("{id}", bad))
        check(client, r, path, 422)
        assert r.json()["error"]["code"] == "invalid"
    # 2^31-1 fits PostgreSQL's 32-bit id column: looked up, not found
    check(client, client.request(method, url.replace("{id}", str(MAX_ID))), path, 404)


def test_a_step_index_out_of_range_is_422(client, seeded) -> None:
    eid = seeded["episode_ids"][0]
    path = "/api/v1/episodes/{episode_id}/frames/{t}.png"
    check(client, client.get(f"/api/v1/episodes/{eid}/frames/{TOO_BIG}.png"), path, 422)
    check(client, client.get(f"/api/v1/episodes/{eid}/frames/-1.png"), path, 422)
    check(client, client.get(f"/api/v1/episodes/{eid}/frames/99.png"), path, 404)  # in range, no such step
    check(client, client.get(f"/api/v1/episodes/{eid}/frames/0.png"), path, 200)


@pytest.mark.parametrize("route", ["/api/v1/episodes", "/api/v1/jobs", "/api/v1/sessions"])
def test_offsets_and_limits_are_bounded(client, seeded, route: str) -> None:
    for query, field in [("offset=-1", "offset"), (f"offset={TOO_BIG}", "offset"), ("limit=-1", "limit"),
                         ("limit=0", "limit"), (f"limit={MAX_PAGE + 1}", "limit"), (f"limit={TOO_BIG}", "limit")]:
        r = client.get(f"{route}?{query}")
        check(client, r, route, 422)
        assert r.json()["error"]["field"] == f"query.{field}"
    r = client.get(f"{route}?limit=1&offset=0")
    check(client, r, route, 200)
    items = r.json() if route == "/api/v1/sessions" else r.json()["items"]
    assert len(items) <= 1
    if route == "/api/v1/episodes":  # limit=-1 once answered everything on SQLite
        assert len(items) == 1 and r.json()["total"] == 2
        assert client.get(f"{route}?offset={MAX_ID}").json()["items"] == []


def test_ids_and_counts_in_bodies_and_filters_are_bounded(client, seeded) -> None:
    eid = seeded["episode_ids"][0]
    bad_bodies = [
        ("/api/v1/datasets", {"name": "x", "episode_ids": [eid, 2**40]}, "episode_ids"),
        ("/api/v1/datasets", {"name": "x", "filter": {"session_id": 2**63}}, "filter.session_id"),
        ("/api/v1/datasets", {"name": "x", "filter": {"min_length": -1}}, "filter.min_length"),
        ("/api/v1/jobs", {"dataset_id": 2**40}, "dataset_id"),
        ("/api/v1/jobs", {"dataset_id": 1, "seed": 2**31}, "seed"),
        ("/api/v1/jobs", {"dataset_id": 1, "seed": False}, "seed"),
        ("/api/v1/deployments", {"model_id": 2**63}, "model_id"),
    ]
    for path, body, field in bad_bodies:
        r = client.post(path, json=body)
        check(client, r, path, 422)
        assert r.json()["error"]["field"].startswith(f"body.{field}"), r.json()
    for query, field in [(f"session_id={TOO_BIG}", "session_id"), ("min_length=-1", "min_length"),
                         ("operator=a%00b", "operator"), ("date_to=0", "date_to"), ("kind=other", "kind")]:
        r = client.get(f"/api/v1/episodes?{query}")
        check(client, r, "/api/v1/episodes", 422)
        assert r.json()["error"]["field"] == f"query.{field}"
    r = client.get("/api/v1/episodes?session_id=2147483647&kind=all")
    assert r.status_code == 200 and r.json()["total"] == 0


def test_string_ids_with_control_characters_are_422(client) -> None:
    # a NUL reached PostgreSQL, which refuses it in text (a 500)
    check(client, client.get("/api/v1/phantoms/default%00"), "/api/v1/phantoms/{phantom_id}", 422)
    check(client, client.get("/api/v1/policy/sessions/a%00b"), "/api/v1/policy/sessions/{session_id}", 422)
    check(client, client.get("/api/v1/phantoms/" + "a" * 101), "/api/v1/phantoms/{phantom_id}", 422)
    check(client, client.get("/api/v1/phantoms/nope"), "/api/v1/phantoms/{phantom_id}", 404)
    r = client.patch("/api/v1/episodes/1", json={"notes": "a\x00b"})
    check(client, r, "/api/v1/episodes/{episode_id}", 422)
    assert r.json()["error"]["field"] == "body.notes"


# ----------------------------------------------------------------------------- phantoms: base64, PNG, shape
def _definition(**changes) -> dict:
    d = Phantom.default().to_json()
    d.update({"id": "p2", **changes})
    return d


def _png(mask: np.ndarray) -> str:
    return base64.b64encode(cv2.imencode(".png", mask.astype(np.uint8) * 255)[1].tobytes()).decode()


def test_phantom_mask_bad_base64_or_not_png_is_422_naming_the_field(client) -> None:
    path = "/api/v1/phantoms"
    for text, says in [("not base64!", "base64"), ("QUJ", "base64"), (base64.b64encode(b"GIF89a....").decode(), "PNG")]:
        r = client.post(path, json={"definition": _definition(), "vessel_mask_png_base64": text})
        check(client, r, path, 422)
        assert r.json()["error"]["field"] == "vessel_mask_png_base64" and says in r.json()["error"]["message"]
    assert client.get("/api/v1/phantoms/p2").status_code == 404  # nothing stored


def test_phantom_mask_size_is_read_from_the_png_header_before_decoding(client) -> None:
    # a 60000 x 60000 PNG header on a tiny file: refused from the header, never decoded (3.6 GB of pixels)
    png = bytearray(base64.b64decode(_png(np.zeros((8, 8), bool))))
    png[16:24] = (60000).to_bytes(4, "big") * 2
    r = client.post("/api/v1/phantoms", json={"definition": _definition(),
                                              "vessel_mask_png_base64": base64.b64encode(bytes(png)).decode()})
    check(client, r, "/api/v1/phantoms", 422)
    assert r.json()["error"]["field"] == "vessel_mask_png_base64" and "60000x60000" in r.json()["error"]["message"]
    mask = Phantom.default().vessel_mask.copy()
    mask[0, 0] = True  # differs from the rasterised one: the given mask is the one stored
    r = client.post("/api/v1/phantoms", json={"definition": _definition(), "vessel_mask_png_base64": _png(mask)})
    check(client, r, "/api/v1/phantoms", 201)
    stored = cv2.imdecode(np.frombuffer(client.get("/api/v1/phantoms/p2/mask.png").content, np.uint8), 0) > 127
    assert np.array_equal(stored, mask)


def test_phantom_definitions_are_bounded_before_rasterising(client) -> None:
    d = Phantom.default().to_json()
    bad = [
        (_definition(shape=[100_000, 100_000]), "definition.shape"),  # 10 GB of mask to rasterise
        (_definition(id="../../etc/x"), "definition.id"),  # names a file in the dataset export
        (_definition(id="a\nb"), "definition.id"),
        (_definition(radius=[1e9] * len(d["radius"])), "definition.radius"),
        (_definition(nodes=[[0.0, 0.0]] * 20_001), "definition.nodes"),
        (_definition(outset_node=-1), "definition.outset_node"),
        ({k: v for k, v in _definition().items() if k != "edges"}, "definition.edges"),
    ]
    for definition, field in bad:
        r = client.post("/api/v1/phantoms", json={"definition": definition})
        check(client, r, "/api/v1/phantoms", 422)
        assert r.json()["error"]["field"].startswith(f"body.{field}"), (field, r.json())
    r = client.post("/api/v1/phantoms", json={"definition": _definition(radius=d["radius"][:-1])})
    check(client, r, "/api/v1/phantoms", 422)  # the library's own consistency check
    assert r.json()["error"]["field"] == "definition"
    check(client, client.post("/api/v1/phantoms", json={"definition": d}), "/api/v1/phantoms", 200)  # exists


# ----------------------------------------------------------------------------- Content-Disposition
def filename_of(header: str) -> str:
    """The file name a browser takes from ``header`` (RFC 6266: ``filename*`` over ``filename``)."""
    msg = Message()  # the compat32 parser keeps both parameters (EmailMessage folds them into one)
    msg["Content-Disposition"] = header
    params = msg.get_params(header="content-disposition")
    extended = [v for k, v in params if k == "filename" and isinstance(v, tuple)]  # RFC 5987 / 2231, decoded
    if extended:
        return collapse_rfc2231_value(extended[0])
    return next(v for k, v in params if k == "filename")


NASTY = ['quo"te', "back\\slash", "semi;colon = x", "ünïcødé 日本", "..", "a/b", "%41 100%", "filename*=x"]


@pytest.mark.parametrize("name", NASTY)
def test_content_disposition_parses_back_to_the_name(name: str) -> None:
    header = content_disposition(f"{name}.zip")
    assert "\r" not in header and "\n" not in header and header.isascii()
    assert filename_of(header) == f"{name.replace('/', '_').replace(chr(92), '_')}.zip"  # a name, never a path
    fallback = header.split('filename="', 1)[1].split('"', 1)[0]
    assert fallback.endswith(".zip") and not set(fallback) & set('"\\/;') and fallback.strip("._")


def test_content_disposition_replaces_control_characters() -> None:
    assert filename_of(content_disposition("a\r\nSet-Cookie: x=1\x00.npz")) == "a__Set-Cookie: x=1_.npz"


def test_dataset_names_without_control_characters_and_a_safe_export_header(client, seeded) -> None:
    for name in ["a\r\nX-Evil: 1", "tab\there", "nul\x00", "", "x" * 201]:
        r = client.post("/api/v1/datasets", json={"name": name, "filter": {}})
        check(client, r, "/api/v1/datasets", 422)
        assert r.json()["error"]["field"] == "body.name"
    name = 'quo"te; ünï/x'
    r = client.post("/api/v1/datasets", json={"name": name, "filter": {}})
    check(client, r, "/api/v1/datasets", 201)
    r = client.get(f"/api/v1/datasets/{r.json()['id']}/export.zip")
    check(client, r, "/api/v1/datasets/{dataset_id}/export.zip", 200)
    assert filename_of(r.headers["content-disposition"]) == 'quo"te; ünï_x.zip'
    eid = seeded["episode_ids"][0]
    r = client.get(f"/api/v1/episodes/{eid}/arrays.npz")
    check(client, r, "/api/v1/episodes/{episode_id}/arrays.npz", 200)
    assert filename_of(r.headers["content-disposition"]) == client.get(f"/api/v1/episodes/{eid}").json()["name"] + ".npz"


def test_explicit_episode_lists_are_looked_up_in_chunks(client, seeded) -> None:
    # 40000 ids exceeded SQLite's 32766 bound values in one IN (...) (an OperationalError, a 500)
    r = client.post("/api/v1/datasets", json={"name": "many", "episode_ids": list(range(1, 40_001))})
    check(client, r, "/api/v1/datasets", 422)
    assert r.json()["error"]["field"] == "episode_ids" and "not found" in r.json()["error"]["message"]


# ----------------------------------------------------------------------------- the schema's side
def test_every_api_route_documents_the_shared_codes_and_its_own(client) -> None:
    spec = schema(client)
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            codes = {int(c) for c in op["responses"]}
            if path.startswith("/api/v1/"):
                assert set(API_ROUTE) <= codes, (method, path, codes)
                if "{" in path and not path.endswith("/current"):
                    assert 404 in codes, (method, path)
            for c in codes - {200, 201, 202, 204}:  # every error is the one error body (readyz: its checks)
                assert "ErrorBody" in str(op["responses"][str(c)]) or (path, c) == ("/readyz", 503), (method, path, c)
    assert 409 in documented(client, "DELETE", "/api/v1/datasets/{dataset_id}")
    assert 409 in documented(client, "POST", "/api/v1/jobs/{job_id}/cancel")
    assert {404, 409, 413, 422, 503} <= documented(client, "POST", "/api/v1/policy/sessions/{session_id}/act")
    assert {413, 503} <= documented(client, "GET", "/healthz")
    episode_id = next(p for p in spec["paths"]["/api/v1/episodes/{episode_id}"]["get"]["parameters"]
                      if p["name"] == "episode_id")
    assert episode_id["schema"]["minimum"] == 1 and episode_id["schema"]["maximum"] == MAX_ID
    params = {p["name"]: p["schema"] for p in spec["paths"]["/api/v1/jobs"]["get"]["parameters"]}
    assert params["limit"]["minimum"] == 1 and params["limit"]["maximum"] == MAX_PAGE
    assert params["offset"]["minimum"] == 0


def test_a_405_names_every_method_of_the_path(client) -> None:
    r = client.request("PUT", "/api/v1/datasets/1")
    assert r.status_code == 405
    assert set(r.headers["allow"].split(", ")) == {"GET", "DELETE"}


def test_every_405_names_exactly_the_methods_its_path_documents(client) -> None:
    """On every documented path, a method it lacks is a 405 whose ``Allow`` is the path's documented
    methods: a literal path beside a templated one (``/sessions/{session_id}``) must not borrow its GET."""
    import re

    spec = client.get("/openapi.json").json()
    checked = 0
    for path, ops in spec["paths"].items():
        documented = {m.upper() for m in ops}
        for method in sorted({"GET", "POST", "PUT", "PATCH", "DELETE"} - documented):
            r = client.request(method, re.sub(r"\{[^}]+\}", "1", path))
            if r.status_code == 405:
                checked += 1
                assert set(r.headers["allow"].split(", ")) == documented, (method, path, r.headers["allow"])
    assert checked > 50  # most paths were probed


def test_auth_codes_are_documented_where_they_are_answered(db_url: str, tmp_path: Path) -> None:
    from fastapi.testclient import TestClient

    from backend.app import create_app
    from backend.runtime import Runtime
    from tests.backend.conftest import make_settings

    rt = Runtime(make_settings(db_url, tmp_path, require_auth=True, admin_token="t" * 40))
    try:
        with TestClient(create_app(runtime=rt)) as c:
            check(c, c.get("/api/v1/episodes/1"), "/api/v1/episodes/{episode_id}", 401)
            r = c.post("/api/v1/tokens", json={"name": "reader"}, headers={"Authorization": "Bearer " + "t" * 40})
            reader = {"Authorization": f"Bearer {r.json()['token']}"}
            check(c, c.delete("/api/v1/datasets/1", headers=reader), "/api/v1/datasets/{dataset_id}", 403)
    finally:
        rt.close()


# ----------------------------------------------------------------------------- a database that is not there
def test_a_missing_postgresql_database_is_one_line_naming_it_and_how_to_create_it() -> None:
    url = make_url(PG_ADMIN_URL).set(database="casog_does_not_exist").render_as_string(hide_password=False)
    engine = make_engine(url)
    with pytest.raises(DatabaseUnavailable) as e:
        check_reachable(engine)
    engine.dispose()
    msg = e.value.message
    assert "\n" not in msg and '"casog_does_not_exist" does not exist' in msg and "createdb" in msg
    down = make_engine("postgresql+psycopg://postgres@127.0.0.1:1/x")  # nothing listens on port 1
    with pytest.raises(DatabaseUnavailable, match="cannot connect to the database .*is PostgreSQL running"):
        check_reachable(down)


def test_casog_serve_on_a_missing_database_prints_one_line_and_exits(tmp_path: Path) -> None:
    url = make_url(PG_ADMIN_URL).set(database="casog_does_not_exist").render_as_string(hide_password=False)
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASOG_")}
    env.update(CASOG_DATABASE_URL=url, CASOG_DATA_DIR=str(tmp_path / "data"), PYTHONPATH=str(ROOT))
    out = subprocess.run([sys.executable, "-m", "casog.cli", "serve", "--no-viewer", "--port", "1"], env=env,
                         cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert out.returncode == 1
    lines = [line for line in (out.stdout + out.stderr).splitlines() if line.strip()]
    assert len(lines) == 1 and "casog_does_not_exist" in lines[0] and "createdb" in lines[0], lines
