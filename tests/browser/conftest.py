"""Fixtures for the browser tests: a real server, a real browser, screenshots.

Reuse them from any module under ``tests/browser/`` (they are package-scoped — one server and one browser for all of tests/browser/ — where that makes the
suite fast; a test must not assume a pristine server beyond the seeded demonstrations — name what it creates
uniquely and look it up by that name).

``running_server(settings, seed=False, viewer=True)`` (a context manager)
    The same server on other settings (a test's own trainer, loader or thresholds), for a module fixture.
``live_server`` (package)
    A real uvicorn server in a background thread on a free ``127.0.0.1`` port, built by
    ``backend.app.create_app``: SQLite database and data folder in a temporary directory,
    ``CASOG_REQUIRE_AUTH=true`` with a random admin token, the embedded queue consumer ON with the REAL
    trainer (the default ``python -m casog.cli``), ``eval_episodes=3``, and the synthetic
    volunteers' 42 demonstrations stored (``backend.bootstrap.prepare``, as ``casog serve --seed-demo``
    does, but without its demo training job: no model has TD errors until a test trains one), and the replay viewer (``backend.viewer.app.ReplayViewer``, viser) on another free port on the same runtime and settings,
    reached through the server's ``/viewer/`` proxy as in ``casog serve`` (docs/viewer.md). It is a
    :class:`LiveServer` with ``.url`` (``http://127.0.0.1:PORT``), ``.token`` (the admin token),
    ``.runtime`` (the :class:`backend.runtime.Runtime` the server runs on, for direct database looks),
    ``.settings`` and ``.api(method, path, **httpx_kwargs)`` → ``httpx.Response`` (``/api/v1`` prefixed,
    admin token sent).
``browser`` (package)
    A Playwright chromium :class:`~playwright.sync_api.Browser` (``/usr/bin/chromium``; nothing is
    downloaded).
``page`` (function)
    A fresh context (1366×768, the laptop screen the pages are made for) and page, closed afterwards.
    Console errors and failed page scripts are collected in ``page.casog_errors`` (a list of strings).
``signed_in_page`` (function)
    ``page`` after signing in with the admin token through ``signin.html`` (token kept for the tab).
``shot(page, name)`` (a fixture that returns a function)
    Saves a full-page PNG to ``$CASOG_ARTIFACTS_DIR/screenshots/NAME.png`` (default
    ``test-artifacts/screenshots/`` under the repository root) and returns its path.

The pages built on ``assets/common.js`` set ``<html data-ready="true">`` (``pageReady()``) once their
handlers are attached and their first data is shown: wait for ``html[data-ready=true]`` after a
``page.goto`` before typing or clicking.
"""

from __future__ import annotations

import os
import secrets
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from backend.runtime import Runtime
from backend.settings import Settings

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("CASOG_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
VIEWPORT = {"width": 1366, "height": 768}
EXPECT_TIMEOUT_MS = 10_000  # expect() polls this long: the test machine is a shared 2-core one


@pytest.fixture(scope="session", autouse=True)
def _expect_timeout() -> None:
    from playwright.sync_api import expect

    expect.set_options(timeout=EXPECT_TIMEOUT_MS)


@dataclass
class LiveServer:
    url: str
    token: str
    runtime: Runtime
    settings: Settings

    def api(self, method: str, path: str, **kw) -> httpx.Response:
        """A request to ``/api/v1{path}`` with the admin token."""
        headers = {"Authorization": f"Bearer {self.token}", **kw.pop("headers", {})}
        return httpx.request(method, f"{self.url}/api/v1{path}", headers=headers, timeout=30, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="package")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    root = tmp_path_factory.mktemp("live")
    token = "casog_test_" + secrets.token_hex(24)
    settings = Settings(database_url=f"sqlite:///{root / 'casog.db'}", data_dir=root / "data",
                        environment="development", require_auth=True, admin_token=token,
                        embedded_worker=True, eval_episodes=3, heartbeat_interval_s=0.5,
                        maintenance_every_s=5.0, viewer_port=_free_port(), _env_file=None)
    # startup, then the seed; the lifespan does not repeat startup. Without the demo training job that
    # `casog serve --seed-demo` queues: on the real trainer it would hold the consumer (and the cores) for
    # minutes while tests wait for jobs of their own, then give every demo episode TD errors.
    with running_server(settings, seed=True) as server:
        yield server


@contextmanager
def running_server(settings: Settings, seed: bool = False, viewer: bool = True) -> Iterator[LiveServer]:
    """A uvicorn server on a free port in a thread, on a runtime of ``settings`` (its ``admin_token`` is the
    server's ``.token``), started up (and seeded with the synthetic volunteers when ``seed``), with the
    replay viewer on ``settings.viewer_port`` when ``viewer``; everything stopped afterwards."""
    import uvicorn

    from backend import bootstrap
    from backend.app import create_app

    rt = Runtime(settings)
    bootstrap.prepare(rt, seed=seed, demo_job=False)
    port = _free_port()
    while port == settings.viewer_port:
        port = _free_port()
    server = uvicorn.Server(uvicorn.Config(create_app(runtime=rt, started_up=True), host="127.0.0.1", port=port,
                                           log_level="warning", lifespan="on"))
    thread = threading.Thread(target=server.run, name="casog-live-server", daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            pytest.fail("the live server did not start", pytrace=False)
        time.sleep(0.05)
    replay = None
    try:
        if viewer:
            from backend.viewer.app import ReplayViewer

            replay = ReplayViewer(rt, "127.0.0.1", settings.viewer_port)  # refuses a port taken meanwhile
        yield LiveServer(url=f"http://127.0.0.1:{port}", token=settings.admin_token.get_secret_value(), runtime=rt,
                         settings=settings)
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        if replay is not None:
            replay.stop()
        rt.close()


@pytest.fixture(scope="package")  # ended with this package: Playwright's sync API holds an event loop
def browser() -> Iterator:
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"no chromium at {CHROMIUM} (apt install chromium; set CASOG_CHROMIUM elsewhere)", pytrace=False)
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


@pytest.fixture
def page(browser, live_server: LiveServer) -> Iterator:
    context = browser.new_context(viewport=VIEWPORT, base_url=live_server.url)
    context.set_default_timeout(15_000)
    pg = context.new_page()
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    pg.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
    pg.casog_errors = errors
    yield pg
    context.close()


def sign_in(page, token: str):
    """Sign ``page`` in on the sign-in page with ``token`` (the admin token of the test server)."""
    page.goto("/ui/signin.html")
    page.locator("html[data-ready=true]").wait_for(state="attached")
    page.get_by_label("API token").fill(token)
    page.get_by_role("button", name="Sign in").click()
    page.locator("#who-name").filter(has_text="admin").wait_for()
    return page


@pytest.fixture
def signed_in_page(page, live_server: LiveServer):
    return sign_in(page, live_server.token)


@pytest.fixture(scope="session")
def artifacts_dir() -> Path:
    d = Path(os.environ.get("CASOG_ARTIFACTS_DIR", REPO / "test-artifacts")) / "screenshots"
    d.mkdir(parents=True, exist_ok=True)
    return d


@pytest.fixture
def shot(artifacts_dir: Path) -> Callable:
    def take(page, name: str) -> Path:
        path = artifacts_dir / f"{name}.png"
        page.screenshot(path=str(path), full_page=True)
        return path

    return take
