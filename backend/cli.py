"""The service's commands: ``casog serve``, ``casog worker``, ``casog viewer``, ``casog upload`` and
``casog token`` (``backend.token_cli``).

The ``casog`` command finds them through the ``casog.commands`` entry-point group (``register``), so
the library never imports the service. What ``serve`` does before serving is ``backend.bootstrap``.
Everything heavier than typer is imported inside the command functions (``casog --help`` stays instant).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    import httpx

    from backend.runtime import Runtime


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
    app.command("worker")(worker)
    app.command("upload")(upload)
    app.command("viewer")(viewer)
    app.add_typer(token_app(), name="token")


def token_app() -> typer.Typer:
    from backend.token_cli import app

    return app


def serve(
    host: str | None = typer.Option(None, "--host", help="interface to bind (default CASOG_HOST, 127.0.0.1); with "
                                    "CASOG_REQUIRE_AUTH=false only a loopback one"),
    port: int = typer.Option(8000, "--port", help="TCP port"),
    seed_demo: bool = typer.Option(False, "--seed-demo", help="also load the synthetic volunteer dataset"),
    log_level: str = typer.Option("info", "--log-level", help="uvicorn log level"),
    with_viewer: bool = typer.Option(True, "--viewer/--no-viewer", help="also run the replay viewer process "
                                     "(one per deployment: --no-viewer on further API processes)"),
) -> None:
    """Run the platform service (API, embedded job queue consumer unless CASOG_QUEUE_URL is Redis).

    Settings come from CASOG_* variables and .env: CASOG_DATABASE_URL (default sqlite:///./data/casog.db),
    CASOG_QUEUE_URL (redis://... for separate `casog worker` processes), CASOG_DATA_DIR, ...
    On first start it migrates the database and registers the default phantom.

    Authentication is on: it prints a sign-in link that carries an admin token (kept in
    CASOG_DATA_DIR/signin.token), unless CASOG_ADMIN_TOKEN is set. CASOG_REQUIRE_AUTH=false is refused
    unless the host is a loopback address.
    """
    import uvicorn
    from pydantic import ValidationError

    from backend import bootstrap
    from backend.app import create_app
    from backend.runtime import Runtime
    from backend.settings import get_settings

    try:
        settings = get_settings(**({"host": host} if host is not None else {}))
    except ValidationError as e:
        reasons = "; ".join(str(err["msg"]).removeprefix("Value error, ") for err in e.errors())
        typer.echo(f"error: casog serve refuses to start: {reasons}", err=True)
        raise typer.Exit(2) from None
    host = settings.host
    rt = Runtime(settings)
    new_token = bootstrap.prepare(rt, seed=seed_demo)  # startup once, here: the lifespan skips it
    viewer_proc = None
    if with_viewer and rt.settings.viewer_upstream is None:  # an explicit upstream: it runs elsewhere
        from backend.viewer import process

        try:  # returns once it answers as this deployment's viewer; a port it cannot bind is an error
            viewer_proc = process.start(rt.settings)
        except process.ViewerStartError as e:
            typer.echo(f"error: casog serve: {e}", err=True)
            rt.close()
            raise typer.Exit(1) from None
        # uvicorn re-raises SIGTERM/SIGINT after its shutdown: the handlers installed here stop the viewer
        # then, where the `finally` below may never run (backend/viewer/process.py)
        process.stop_with_this_process(viewer_proc)
    typer.echo(_banner(rt, host, port, new_token, viewer_proc is not None))
    try:
        uvicorn.run(create_app(runtime=rt, started_up=True), host=host, port=port, log_level=log_level)
    finally:
        if viewer_proc is not None:
            process.stop(viewer_proc)


def _banner(rt: Runtime, host: str, port: int, sign_in_token: str | None, viewer: bool = False) -> str:
    """Where to open the service, how to sign in, and what it runs on."""
    from sqlalchemy.engine import make_url

    from backend.settings import WILDCARD_HOSTS

    s = rt.settings
    wildcard = host.strip("[]") in WILDCARD_HOSTS
    shown = "127.0.0.1" if wildcard else host.strip("[]")  # on every interface: this machine's is one of them
    url = f"http://{f'[{shown}]' if ':' in shown else shown}:{port}"
    db = make_url(s.database_url).render_as_string(hide_password=True)
    if s.queue_url:
        queue = f"{rt.queue.kind} queue {s.queue_url} — start `casog worker` processes to run jobs"
    elif s.embedded_worker:
        queue = f"embedded consumer on the SQLite queue {s.data_dir / 'queue.db'}"
    else:
        queue = "SQLite queue without a consumer (CASOG_EMBEDDED_WORKER=false): start `casog worker`"
    warning = []
    if not s.require_auth:  # the settings allow this on a loopback host only
        auth = (f"OFF (CASOG_REQUIRE_AUTH=false): anyone on this machine can use the API and steer the robot; "
                f"allowed only because {host} is a loopback address")
        warning = ["", "  " + "!" * 100, "  ! WARNING: authentication is OFF. Every process and every user of this machine "
                   "can do everything at", f"  ! {url}, steering the robot included. Unset CASOG_REQUIRE_AUTH to "
                   "turn it on.",
                   "  " + "!" * 100, ""]
    elif sign_in_token:
        auth = (f"on — the link above signs in with an admin token kept in {s.data_dir / 'signin.token'}\n"
                "            (revoke it with DELETE /api/v1/tokens/{id}: the next start makes a new one)")
    elif s.admin_token is not None:
        auth = (f"on — sign in at {url}/ui/signin.html with CASOG_ADMIN_TOKEN (or open "
                f"{url}/ui/signin.html#token=<CASOG_ADMIN_TOKEN>); POST /api/v1/tokens makes scoped tokens")
    else:
        auth = "on: send an admin token you created before (POST /api/v1/tokens makes scoped ones)"
    hosts = s.resolved_allowed_hosts
    listen = f"{host}:{port}" + (" (every interface)" if wildcard else "")
    hosts_line = ("any Host name (bound to every interface; set CASOG_ALLOWED_HOSTS to the names clients use)"
                  if hosts is None else "Host " + ", ".join(sorted(hosts)))
    if viewer:
        shown_viewer = f"{url}/viewer/ (proxied; viser process on {s.viewer_host}:{s.viewer_port})"
    elif s.viewer_upstream:
        shown_viewer = f"{url}/viewer/ (proxied to {s.viewer_upstream})"
    else:
        shown_viewer = f"not started (--no-viewer); {url}/viewer/ proxies to {s.resolved_viewer_upstream}"
    return "\n".join(warning + [
        f"casog serve: open {f'{url}/ui/signin.html#token={sign_in_token}' if sign_in_token else f'{url}/'}",
        "             (the pages: review, train, deploy, teleoperate)",
        f"  auth:     {auth}",
        f"  listens:  {listen}; answers to {hosts_line}",
        f"  API:      {url}/docs (with examples); health {url}/readyz",
        f"  database: {db}",
        f"  storage:  {s.resolved_storage_url} (blobs, job folders)",
        f"  jobs:     {queue}",
        f"  viewer:   {shown_viewer}",
    ] + warning)


def viewer(
    host: str | None = typer.Option(None, "--host", help="interface to bind (default CASOG_VIEWER_HOST, 127.0.0.1)"),
    port: int | None = typer.Option(None, "--port", help="TCP port (default CASOG_VIEWER_PORT, 8081)"),
    parent_pid: int | None = typer.Option(None, "--parent-pid", hidden=True,
                                          help="stop when this process is no longer the parent (casog serve)"),
) -> None:
    """Run the replay viewer (viser) — one per deployment; `casog serve` starts one unless --no-viewer.

    It lets in only requests that carry the proof of this deployment's /viewer/ proxy (a straight request,
    or one naming another Host, gets 403); open it through the service's /viewer/ (the episode page's
    link), which lets in only callers with the `read` scope. Same CASOG_* settings as the service.
    """
    import logging

    from backend.runtime import Runtime
    from backend.settings import get_settings
    from backend.viewer import app as viewer_app

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    logging.getLogger("websockets").setLevel(logging.WARNING)  # one line per browser connection otherwise
    from pydantic import ValidationError

    try:
        settings = get_settings()
    except ValidationError as e:
        reasons = "; ".join(str(err["msg"]).removeprefix("Value error, ") for err in e.errors())
        typer.echo(f"error: casog viewer refuses to start: {reasons}", err=True)
        raise typer.Exit(2) from None
    host, port = host or settings.viewer_host, settings.viewer_port if port is None else port
    rt = Runtime(settings)
    try:
        viewer_app.run(rt, host, port, parent_pid)
    except OSError as e:
        typer.echo(f"error: casog viewer: {e}", err=True)
        raise typer.Exit(1) from None
    finally:
        rt.close()


def worker(
    concurrency: int = typer.Option(1, "--concurrency", help="jobs run at once (one per GPU)"),
) -> None:
    """Run a job-queue consumer (production: CASOG_QUEUE_URL=redis://..., one worker per GPU).

    SIGTERM/SIGINT stop it: a running job's trainer is stopped and the job re-queued to resume.
    """
    import logging
    import signal

    from backend.runtime import Runtime
    from backend.settings import get_settings

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    settings = get_settings()
    if not settings.queue_url:
        typer.echo("note: no CASOG_QUEUE_URL; consuming the SQLite queue in "
                   f"{settings.data_dir / 'queue.db'} (casog serve runs a consumer of its own)", err=True)
    rt = Runtime(settings)
    q = rt.queue
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: q.stop_event.set())
    q.start_consumer(concurrency)
    typer.echo(f"casog worker: consuming the {q.kind} queue {settings.queue_name!r} with {concurrency} slot(s)")
    while not q.stop_event.wait(0.5):
        pass
    rt.close()


def upload(
    directory: Path = typer.Argument(..., help="a dataset folder: phantoms/ and *.npz episodes"),
    url: str = typer.Option("http://127.0.0.1:8000", "--url", help="the service's base URL"),
    token: str | None = typer.Option(None, "--token", envvar="CASOG_TOKEN", help="API token"),
    robot: str | None = typer.Option(None, "--robot", help="robot name for the session metadata"),
    device: str | None = typer.Option(None, "--device", help="device (guidewire) for the session metadata"),
    notes: str | None = typer.Option(None, "--notes", help="session notes"),
) -> None:
    """Upload a folder of episodes: one session per (operator, phantom), phantoms registered first."""
    import base64
    import json

    import httpx
    from tqdm import tqdm

    from casog.data.episode import EpisodeFormatError, load_episode

    paths = sorted(directory.glob("*.npz"))
    if not paths:
        raise typer.BadParameter(f"{directory}: no *.npz episode files")
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    groups: dict[tuple[str, str], list[Path]] = {}
    for p in paths:  # validate locally first: fail on the file at fault before sending anything
        try:
            ep = load_episode(p)
        except EpisodeFormatError as e:
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
        groups.setdefault((str(ep.meta["operator_id"]), str(ep.meta["phantom_id"])), []).append(p)
    with httpx.Client(base_url=url.rstrip("/"), headers=headers, timeout=300) as http:
        for js in sorted((directory / "phantoms").glob("*.json")):
            png = js.with_suffix(".png")
            body = {"definition": json.loads(js.read_text())}
            if png.exists():
                body["vessel_mask_png_base64"] = base64.b64encode(png.read_bytes()).decode()
            r = http.post("/api/v1/phantoms", json=body)
            _check(r, f"phantom {js.name}")
        total = sum(p.stat().st_size for p in paths)
        with tqdm(total=total, unit="B", unit_scale=True, desc="upload") as bar:
            for (operator, phantom), files in sorted(groups.items()):
                meta = {"phantom_id": phantom, "robot": robot, "device": device, "notes": notes}
                parts = [("files", (p.name, p.read_bytes(), "application/octet-stream")) for p in files]
                r = http.post("/api/v1/sessions", data={"metadata": json.dumps(meta)}, files=parts)
                _check(r, f"session of {operator}")
                out = r.json()
                bar.update(sum(p.stat().st_size for p in files))
                bar.write(f"{operator} @ {phantom}: session {out['id']}, episodes {out['episode_ids']}"
                          + ("" if out["created"] else " (already stored)"))


def _check(r: httpx.Response, what: str) -> None:
    if r.status_code < 400:
        return
    try:
        err = r.json()["error"]
        where = " ".join(f"{k}={err[k]}" for k in ("file", "field") if err.get(k))
        msg = f"{err['message']} {f'({where})' if where else ''}"
    except Exception:  # noqa: BLE001
        msg = r.text[:500]
    typer.echo(f"error: {what}: HTTP {r.status_code}: {msg}", err=True)
    raise typer.Exit(1)
