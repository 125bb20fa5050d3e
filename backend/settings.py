"""Service settings (pydantic-settings, env prefix ``CASOG_``, optional ``.env``).

Settings are built by :func:`get_settings` when the app, worker or a command asks for them — never at
import — so tests and processes each build their own.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

DEFAULT_DATABASE_URL = "sqlite:///./data/casog.db"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="CASOG_", env_file=".env", extra="ignore")

    environment: Literal["development", "test", "production"] = "development"
    """``development`` allows the unsafe conveniences (no authentication); anything else refuses them."""

    database_url: str = DEFAULT_DATABASE_URL
    """SQLAlchemy URL; ``postgresql+psycopg://user@host/db`` in production."""

    queue_url: str | None = None
    """``redis://host:6379/0`` dispatches through RedisHuey to ``casog worker`` processes; unset: SqliteHuey
    in ``data_dir/queue.db`` with a consumer inside ``casog serve``."""

    queue_name: str = "casog"
    data_dir: Path = Path("./data")
    storage_url: str | None = None
    """Where blobs, job folders (datasets, checkpoints, models, TensorBoard event files, logs) and the
    viewer's key are kept (``backend/storage.py``): ``file:///path`` — default ``data_dir`` itself, the
    embedded layout — or an object store, ``s3://bucket/prefix`` (``gs://``, ``az://``), with the usual
    credential variables (``AWS_ACCESS_KEY_ID``, ``AWS_SECRET_ACCESS_KEY``, ``AWS_REGION``,
    ``AWS_ENDPOINT_URL`` for MinIO, ``AWS_ALLOW_HTTP=true`` for a plain-HTTP endpoint). With an object
    store, PostgreSQL, Redis and the store are all that API processes and workers share."""
    scratch_dir: Path | None = None
    """This machine's own working folder when storage is an object store: the datasets a worker trains on,
    its run folders, the model folders policies load; default ``data_dir/scratch``. A cache: safe to delete
    between runs."""
    blob_dir: Path | None = None
    """Content-addressed blob store root on a ``file://`` storage; default ``data_dir/blobs``."""
    work_dir: Path | None = None
    """Where training jobs write their run folders on a ``file://`` storage; default ``data_dir/jobs``."""

    embedded_worker: bool = True
    """Run a queue consumer inside ``casog serve`` (only when the queue is SQLite)."""
    migrate_on_start: bool = True
    register_default_phantom: bool = True

    host: str = "127.0.0.1"
    """The interface ``casog serve`` binds (``--host`` overrides it). Authentication may be off only on a
    loopback address; the Host check below also starts from it."""
    require_auth: bool = True
    """Require an API token (``Authorization: Bearer ...``) on every route under ``/api/v1``. It may be
    turned off (``CASOG_REQUIRE_AUTH=false``) only in development and only on a loopback ``host``: then
    anyone on this machine may do everything, and the service says so at start (docs/api.md, Security)."""
    allowed_hosts: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Names the ``Host`` header may carry (without port), besides the loopback names, which are always
    allowed; ``["*"]``: any. Unset: the loopback names and ``host`` — or any name when ``host`` is a
    wildcard (``0.0.0.0``, ``::``), where authentication is then always on. A request for another name is
    refused with 400, so a DNS-rebinding page cannot reach the service."""
    allowed_origins: Annotated[list[str], NoDecode] = Field(default_factory=list)
    """Further origins (``https://lab.example:8443``) whose pages may send state-changing requests
    (POST/PUT/PATCH/DELETE). The service's own origin always may; a request without ``Origin`` (a robot
    bridge, curl) passes; any other ``Origin`` gets 403."""
    admin_token: SecretStr | None = None
    """A token registered (hashed) at start-up, to create further tokens with."""

    max_upload_bytes: int = 512 * 1024 * 1024
    max_episode_bytes: int = 64 * 1024 * 1024
    max_files_per_upload: int = 1000
    max_frame_bytes: int = 8 * 1024 * 1024
    max_frame_pixels: int = 4096 * 4096
    """Largest camera frame (width x height, read from the PNG/JPEG header) decoded on ``/act``."""

    trainer_command: list[str] = Field(default_factory=list)
    """The executable the worker runs with the ``casog`` CLI's ``train --spec``, ``eval --json`` and
    ``td --json`` (``backend/worker.py``); default ``[python, -m, casog.cli]``. Tests pass a fake here."""
    heartbeat_interval_s: float = 2.0
    store_sync_interval_s: float = 15.0
    """With an object store: how often a training worker copies its run folder there (the last complete
    checkpoint, metrics, TensorBoard event files), so that a worker on another host resumes from it."""
    stale_after_s: float = 60.0
    """A running job whose heartbeat is older than this is taken as dead and re-queued (resumed)."""
    maintenance_every_s: float = 5.0
    """How often a consumer looks for stale jobs and for blobs of killed uploads."""
    max_attempts: int = 3
    eval_episodes: int = 50
    eval_seeds: list[int] = Field(default_factory=lambda: [0])
    eval_selections: Annotated[list[Literal["greedy", "sampled", "controls"]], NoDecode] = Field(
        default_factory=lambda: ["greedy", "sampled", "controls"], min_length=1)
    """How each trained model is evaluated (``casog.evaluate.SELECTIONS``; one evaluation each, so that a
    deployment of that selection can pass the gate: ``POST /deployments`` ``selection``): greedy (π's
    argmax, the paper's evaluation), sampled (a draw from π), controls (the per-control mode). At the
    ``cpu`` preset sampling delivered more than the argmax for every CASOG variant (docs/results).
    ``CASOG_EVAL_SELECTIONS=greedy,sampled`` (or JSON)."""

    eval_held_out: bool = True
    """Whether the worker also evaluates each trained model, greedy, on the fixed held-out phantoms no
    training set holds (``casog.sim.phantom_sets.HELD_OUT_PHANTOM_SEEDS``): the "unseen" figure on the models
    page. It never decides a deployment (docs/api.md, "Deployment gate"); ``false`` saves its deliveries."""
    eval_held_out_episodes: int | None = Field(None, ge=1, le=1000)
    """Deliveries per held-out phantom and seed; unset: about ``CASOG_EVAL_EPISODES`` over the whole list
    (at least one per phantom)."""

    deploy_min_success: float = Field(0.9, ge=0.0, le=1.0)
    """The deployment gate: the success rate a model's latest evaluation in the simulator must reach for
    ``POST /deployments`` to serve it without an override (the paper's CASOG reached 0.94, its
    volunteers 39/42 = 0.93)."""
    deploy_max_torque_stop_rate: float = Field(0.02, ge=0.0, le=1.0)
    """The gate: the largest share of evaluated deliveries that may end in a torque stop (the −100
    safety event)."""
    deploy_min_episodes: int = Field(20, ge=1)
    """The gate: the fewest evaluated deliveries it takes as evidence (``CASOG_EVAL_EPISODES`` × seeds)."""

    policy_loader: str = "casog.train.policy:load_policy"
    """``module:function`` taking a model folder and returning an object with
    ``act(obs, prev_obs, prev_action) -> (action, probs)``."""
    policy_threads: int = 1
    """torch threads for inference in an API process (0: torch's default, one per core). One answers a
    single request about as fast on a small network, and concurrent requests then share the cores
    instead of oversubscribing them (2 threads per request on a busy 2-core CPU were 2-10x slower)."""
    torque_threshold: float = 0.8
    """Measured motor torque at or above which the endpoint answers a retract instead of the policy."""
    retract_action: int = 5
    """The action answered on a torque alarm (5 = backward, no rotation)."""

    frontend_dir: Path | None = None
    """The browser pages' folder; default the ``frontend/`` beside ``backend/``."""

    viewer_host: str = "127.0.0.1"
    """Interface the replay viewer (``casog viewer``, viser) binds. It lets in only requests that carry the
    proof of this deployment's ``/viewer/`` proxy (docs/viewer.md); people come in through that proxy.
    Another interface (the compose file's own container) needs authentication on."""
    viewer_port: int = 8081
    """TCP port of the replay viewer process (one per deployment, not one per API worker)."""
    viewer_upstream: str | None = None
    """Where the service's ``/viewer/`` proxy finds the viewer; default ``http://127.0.0.1:<viewer_port>``
    (set it when API processes run on other machines than the viewer)."""
    viewer_secret: SecretStr | None = None
    """Key that signs viewer tickets and cookies; every API process must share it. Unset: a random key
    kept as ``viewer.key`` in the storage (``CASOG_STORAGE_URL``: ``data_dir/viewer.key`` on the local disk, the
    object store otherwise), so API processes agree."""
    signin_link_ttl_s: float = Field(7 * 86400.0, gt=0, le=90 * 86400.0)
    """How long a person's sign-in link (``POST /people``) may be opened, once (default a week)."""
    person_session_ttl_s: float = Field(30 * 86400.0, gt=0, le=365 * 86400.0)
    """How long the browser sign-in that a link is redeemed for lasts (default 30 days; sign out everywhere
    ends it sooner)."""
    viewer_ticket_ttl_s: float = 120.0
    """How long the link from ``GET /api/v1/viewer/link`` may be opened."""
    viewer_cookie_ttl_s: float = 8 * 3600.0
    """How long the viewer cookie (set when a ticket is opened) lets the browser back in."""
    viewer_instance_key: SecretStr | None = None
    """What the viewer proves itself with to the ``/viewer/`` proxy (HMAC of a per-request challenge),
    so a proxy never shows another deployment's viewer that happens to hold the port. Unset: derived
    from the viewer secret and the database, which the viewer process and the API processes share."""

    @field_validator("allowed_hosts", "allowed_origins", "eval_selections", mode="before")
    @classmethod
    def _comma_separated(cls, v):  # CASOG_ALLOWED_HOSTS=a.example,b.example (or JSON)
        if isinstance(v, str):
            v = v.strip()
            if v.startswith("["):
                import json

                return json.loads(v)
            return [x.strip() for x in v.split(",") if x.strip()]
        return v

    @property
    def resolved_allowed_hosts(self) -> frozenset[str] | None:
        """Host names (lower case, no port, no brackets) the ``Host`` header may name; ``None``: any."""
        names = [h.strip().strip("[]").lower() for h in self.allowed_hosts]
        if "*" in names or (not names and self.host.strip("[]") in WILDCARD_HOSTS):
            return None
        return frozenset(LOOPBACK_NAMES).union(names or [self.host.strip("[]").lower()])

    @property
    def resolved_viewer_upstream(self) -> str:
        return (self.viewer_upstream or f"http://127.0.0.1:{self.viewer_port}").rstrip("/")

    @property
    def resolved_frontend_dir(self) -> Path:
        return self.frontend_dir or Path(__file__).resolve().parents[1] / "frontend"

    @property
    def resolved_storage_url(self) -> str:
        return self.storage_url or self.data_dir.resolve().as_uri()

    @property
    def is_local_storage(self) -> bool:
        return self.resolved_storage_url.startswith("file:")

    @property
    def resolved_scratch_dir(self) -> Path:
        return self.scratch_dir or self.data_dir / "scratch"

    @property
    def resolved_blob_dir(self) -> Path:
        return self.blob_dir or self.data_dir / "blobs"

    @property
    def resolved_work_dir(self) -> Path:
        return self.work_dir or self.data_dir / "jobs"

    @property
    def resolved_eval_held_out_episodes(self) -> int:
        from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS

        return self.eval_held_out_episodes or -(-self.eval_episodes // len(HELD_OUT_PHANTOM_SEEDS))

    @property
    def resolved_trainer_command(self) -> list[str]:
        return self.trainer_command or [sys.executable, "-m", "casog.cli"]

    @property
    def is_sqlite(self) -> bool:
        return self.database_url.startswith("sqlite")

    @model_validator(mode="after")
    def _refuse_unsafe_defaults(self) -> Settings:
        problems = []
        if not self.require_auth and not is_loopback(self.host):
            problems.append(f"CASOG_REQUIRE_AUTH=false is allowed only on a loopback address, not on "
                            f"{self.host!r}: anyone who reaches the port would steer the robot")
        if not self.require_auth and "*" in (h.strip() for h in self.allowed_hosts):
            problems.append("CASOG_REQUIRE_AUTH=false cannot go with CASOG_ALLOWED_HOSTS='*': any web page "
                            "could then reach the service under its own name (DNS rebinding) and act as an "
                            "anonymous admin; name the hosts, or turn authentication on")
        if not self.require_auth and not is_loopback(self.viewer_host):
            problems.append(f"CASOG_REQUIRE_AUTH=false is allowed only with the replay viewer on a loopback "
                            f"address, not CASOG_VIEWER_HOST={self.viewer_host!r}: it shows every episode")
        if not self.is_local_storage and (self.blob_dir is not None or self.work_dir is not None):
            problems.append("CASOG_BLOB_DIR and CASOG_WORK_DIR are folders of a file:// storage; with "
                            f"CASOG_STORAGE_URL={self.storage_url} blobs and jobs live in the object store")
        if self.environment == "development":
            if problems:
                raise ValueError("unsafe settings: " + "; ".join(problems))
            return self
        if not self.require_auth:
            problems.append("CASOG_REQUIRE_AUTH must be true")
        if self.admin_token is not None and len(self.admin_token.get_secret_value()) < 32:
            problems.append("CASOG_ADMIN_TOKEN must be at least 32 characters")
        if self.environment == "production" and self.database_url == DEFAULT_DATABASE_URL:
            problems.append("CASOG_DATABASE_URL must be set explicitly (not the relative default)")
        if problems:
            raise ValueError(f"unsafe settings for environment {self.environment!r}: " + "; ".join(problems))
        return self


LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def is_loopback(host: str) -> bool:
    """``localhost``, 127.0.0.0/8 and ``::1`` (brackets allowed); a wildcard or any other address is not."""
    import ipaddress

    host = host.strip().strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def get_settings(**overrides) -> Settings:
    """Build settings from the environment (and ``.env``), with keyword overrides on top."""
    return Settings(**overrides)
