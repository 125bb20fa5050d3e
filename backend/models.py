"""The ORM (SQLAlchemy 2, typed). Arrays live in the blob store; rows keep what queries need."""

from __future__ import annotations

import datetime as dt
from typing import Any

from sqlalchemy import (
    JSON,
    Boolean,
    Connection,
    Date,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
    select,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class UTCDateTime(TypeDecorator):
    """Stored as naive UTC (SQLite keeps no zone), always returned timezone-aware."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=dt.UTC)
        return value.astimezone(dt.UTC).replace(tzinfo=None)

    def process_result_value(self, value: dt.datetime | None, dialect: Any) -> dt.datetime | None:
        return None if value is None else value.replace(tzinfo=dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map = {dt.datetime: UTCDateTime, dict[str, Any]: JSON, list[Any]: JSON}


class Person(Base):
    """Someone who signs in: a name that every record they make carries, and a role (a group of scopes,
    ``backend.services.people.ROLES``). There is no password: an admin hands out sign-in links."""

    __tablename__ = "people"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    role: Mapped[str] = mapped_column(String(20))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class ApiToken(Base):
    """An API token, a person's sign-in link or a browser session made from one; only its sha256 is
    stored, the secret is shown once at creation."""

    __tablename__ = "api_tokens"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(12))
    scopes: Mapped[list[Any]]
    """What the token may do: ``read``, ``upload``, ``train``, ``deploy``, ``robot``, ``admin`` (all of them)."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    last_used_at: Mapped[dt.datetime | None]
    revoked: Mapped[bool] = mapped_column(Boolean, default=False)
    kind: Mapped[str] = mapped_column(String(10), default="token", server_default="token")
    """``token`` (sent as a bearer token: scripts, robots), ``link`` (a sign-in link: only redeemed, once, at
    ``POST /auth/redeem``) or ``session`` (the browser sign-in a link was redeemed for)."""
    person_id: Mapped[int | None] = mapped_column(ForeignKey("people.id"), index=True)
    """Whose it is (None: a token of no person, such as the one ``casog serve`` prints)."""
    expires_at: Mapped[dt.datetime | None]
    """Refused from then on (None: never expires)."""

    person: Mapped[Person | None] = relationship(lazy="joined")


class Operator(Base):
    __tablename__ = "operators"
    id: Mapped[int] = mapped_column(primary_key=True)
    anon_id: Mapped[str] = mapped_column(String(100), unique=True)
    display_name: Mapped[str | None] = mapped_column(String(200))
    experience: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Phantom(Base):
    """A vascular model: the library's phantom JSON (centerline graph, outset, target) and its mask."""

    __tablename__ = "phantoms"
    id: Mapped[str] = mapped_column(String(100), primary_key=True)
    height: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    definition: Mapped[dict[str, Any]]
    """``Phantom.to_json()`` of the library: centerline graph with radii, outset, target."""
    mask_blob: Mapped[str] = mapped_column(String(64))
    """Blob key of the bit-packed vessel mask (``np.packbits`` of the flattened H x W mask)."""
    outset_x: Mapped[float] = mapped_column(Float)
    outset_y: Mapped[float] = mapped_column(Float)
    target_x: Mapped[float] = mapped_column(Float)
    target_y: Mapped[float] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class DemoSession(Base):
    """One sitting of one operator at one phantom: a set of episodes uploaded together."""

    __tablename__ = "demo_sessions"
    id: Mapped[int] = mapped_column(primary_key=True)
    content_hash: Mapped[str] = mapped_column(String(64), unique=True)
    kind: Mapped[str] = mapped_column(String(20), default="demonstration")  # or "autonomous"
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"), index=True)
    phantom_id: Mapped[str] = mapped_column(ForeignKey("phantoms.id"), index=True)
    date: Mapped[dt.date] = mapped_column(Date)
    robot: Mapped[str | None] = mapped_column(String(200))
    device: Mapped[str | None] = mapped_column(String(200))
    notes: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    uploaded_by: Mapped[str | None] = mapped_column(String(100))
    """Who stored it (``backend.services.people.Who``): the person's name, else the token's; None before
    revision 0012 or for what the service stored itself (the demo seed, served deliveries)."""
    uploaded_by_person_id: Mapped[int | None] = mapped_column(Integer)
    """That person's id (a plain number, as every ``*_person_id``: the record outlives the person's tokens)."""

    operator: Mapped[Operator] = relationship()
    episodes: Mapped[list[Episode]] = relationship(back_populates="session", order_by="Episode.index")


class Episode(Base):
    __tablename__ = "episodes"
    __table_args__ = (Index("ix_episodes_filters", "operator_id", "phantom_id", "outcome"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("demo_sessions.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    name: Mapped[str] = mapped_column(String(200))
    blob_key: Mapped[str] = mapped_column(String(64), unique=True)
    """sha256 of the ``.npz`` exactly as uploaded (the library's format); also the idempotency key."""
    operator_id: Mapped[int] = mapped_column(ForeignKey("operators.id"))
    phantom_id: Mapped[str] = mapped_column(ForeignKey("phantoms.id"))
    date: Mapped[dt.date] = mapped_column(Date, index=True)
    outcome: Mapped[str] = mapped_column(String(20))
    success: Mapped[bool] = mapped_column(Boolean)
    length: Mapped[int] = mapped_column(Integer, index=True)
    episode_reward: Mapped[float] = mapped_column(Float, index=True)
    backward_steps: Mapped[int] = mapped_column(Integer, index=True)
    high_speed_rotations: Mapped[int] = mapped_column(Integer)
    low_speed_rotations: Mapped[int] = mapped_column(Integer)
    terminated: Mapped[bool] = mapped_column(Boolean)
    truncated: Mapped[bool] = mapped_column(Boolean)
    height: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    notes: Mapped[str | None] = mapped_column(Text)
    meta: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    start_episode_id: Mapped[int | None] = mapped_column(Integer, index=True)
    """A demonstration begun at a stored state ("Demonstrate here"): the episode at whose step ``start_t`` it
    started (null: the simulator's usual start). A plain number, no foreign key: the record outlives that
    episode, and adding a foreign key would rebuild ``episodes`` on SQLite (cascading away its steps)."""
    start_t: Mapped[int | None] = mapped_column(Integer)
    notes_by: Mapped[str | None] = mapped_column(String(100))
    """Who last wrote ``notes`` (see ``DemoSession.uploaded_by``)."""
    notes_by_person_id: Mapped[int | None] = mapped_column(Integer)

    session: Mapped[DemoSession] = relationship(back_populates="episodes")
    operator: Mapped[Operator] = relationship()
    flags: Mapped[list[EpisodeFlag]] = relationship(cascade="all, delete-orphan", order_by="EpisodeFlag.flag")
    spans: Mapped[list[EpisodeSpan]] = relationship(cascade="all, delete-orphan", passive_deletes=True,
                                                    order_by="(EpisodeSpan.t_start, EpisodeSpan.id)")


class EpisodeFlag(Base):
    __tablename__ = "episode_flags"
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True)
    flag: Mapped[str] = mapped_column(String(50), primary_key=True, index=True)


class EpisodeSpan(Base):
    """A reviewer's label on the steps ``t_start..t_end`` (both included) of an episode: "tip lost 31–38"."""

    __tablename__ = "episode_spans"
    id: Mapped[int] = mapped_column(primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), index=True)
    t_start: Mapped[int] = mapped_column(Integer)
    t_end: Mapped[int] = mapped_column(Integer)
    """``0 ≤ t_start ≤ t_end < length``: steps that have an action (o_T, the last observation, has none)."""
    label: Mapped[str] = mapped_column(String(50), index=True)
    note: Mapped[str | None] = mapped_column(Text)
    author: Mapped[str] = mapped_column(String(100))
    """Who made it: the person's name, else the API token's (``no token (authentication off)`` without one)."""
    author_person_id: Mapped[int | None] = mapped_column(Integer)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class Step(Base):
    """One observation o_t of an episode; ``action``/``reward`` are those taken from it (none at t = T)."""

    __tablename__ = "steps"
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True)
    t: Mapped[int] = mapped_column(Integer, primary_key=True)
    action: Mapped[int | None] = mapped_column(Integer)
    reward: Mapped[float | None] = mapped_column(Float)
    tip_x: Mapped[float] = mapped_column(Float)
    tip_y: Mapped[float] = mapped_column(Float)
    torque: Mapped[float] = mapped_column(Float)
    on_path: Mapped[bool] = mapped_column(Boolean)


class DatasetEpisode(Base):
    __tablename__ = "dataset_episodes"
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"), primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id"), primary_key=True, index=True)


class Dataset(Base):
    """A named set of episodes; frozen (immutable) once a training job uses it."""

    __tablename__ = "datasets"
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    description: Mapped[str | None] = mapped_column(Text)
    filter: Mapped[dict[str, Any]]
    frozen_at: Mapped[dt.datetime | None]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    episodes: Mapped[list[Episode]] = relationship(secondary="dataset_episodes", order_by="Episode.id")


class TrainingJob(Base):
    """The source of truth for a job's state; the queue only dispatches job ids."""

    __tablename__ = "training_jobs"
    id: Mapped[int] = mapped_column(primary_key=True)
    algorithm: Mapped[str] = mapped_column(String(40))
    dataset_id: Mapped[int] = mapped_column(ForeignKey("datasets.id"), index=True)
    preset: Mapped[str] = mapped_column(String(40))
    overrides: Mapped[dict[str, Any]]
    seed: Mapped[int] = mapped_column(Integer)
    config: Mapped[dict[str, Any] | None]
    """The run spec: algorithm, preset, overrides and seed resolved once into a ``TrainConfig``
    (``to_dict``), what the trainer runs (``casog train --spec``). None only on jobs queued before it was
    stored (migration 0008); those are resolved when they run (``jobs.run_spec``)."""
    status: Mapped[str] = mapped_column(String(20), index=True)  # queued running succeeded failed canceled
    stage: Mapped[str | None] = mapped_column(String(40))  # training evaluating td
    progress: Mapped[float] = mapped_column(Float, default=0.0)
    current_step: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int | None] = mapped_column(Integer)
    metrics: Mapped[list[Any]]
    """History: one dict per logged training step (as the trainer writes it)."""
    heartbeat_at: Mapped[dt.datetime | None]
    worker: Mapped[str | None] = mapped_column(String(200))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    error: Mapped[str | None] = mapped_column(Text)
    log_tail: Mapped[str | None] = mapped_column(Text)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    started_at: Mapped[dt.datetime | None]
    finished_at: Mapped[dt.datetime | None]

    dataset: Mapped[Dataset] = relationship()


class Model(Base):
    """A trained model version: safetensors checkpoint and JSON config in the blob store."""

    __tablename__ = "models"
    __table_args__ = (UniqueConstraint("name", "version", name="uq_models_name_version"),)
    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(100))
    version: Mapped[int] = mapped_column(Integer)
    algorithm: Mapped[str] = mapped_column(String(40))
    job_id: Mapped[int | None] = mapped_column(ForeignKey("training_jobs.id"), unique=True)
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"))
    checkpoint_blob: Mapped[str] = mapped_column(String(64))
    config_blob: Mapped[str] = mapped_column(String(64))
    config: Mapped[dict[str, Any]]
    metrics: Mapped[dict[str, Any]]
    training_hours: Mapped[float | None] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    evaluations: Mapped[list[Evaluation]] = relationship(back_populates="model", order_by="Evaluation.id")


class Evaluation(Base):
    """One row of the paper's results table: deliveries in the simulator with a model."""

    __tablename__ = "evaluations"
    id: Mapped[int] = mapped_column(primary_key=True)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"), index=True)
    n_episodes: Mapped[int] = mapped_column(Integer)
    seeds: Mapped[list[Any]]
    success_rate: Mapped[float] = mapped_column(Float)
    backward_steps_mean: Mapped[float | None] = mapped_column(Float)
    backward_steps_std: Mapped[float | None] = mapped_column(Float)
    episode_reward_mean: Mapped[float] = mapped_column(Float)
    episode_reward_std: Mapped[float] = mapped_column(Float)
    training_hours: Mapped[float | None] = mapped_column(Float)
    torque_stop_rate: Mapped[float | None] = mapped_column(Float)
    """Share of the deliveries that ended in a torque stop (−100, the safety event); None: an evaluation
    from before it was recorded, which the deployment gate does not accept."""
    selection: Mapped[str] = mapped_column(String(10), default="greedy", server_default="greedy")
    """How the policy chose its actions in these deliveries (``casog.evaluate.SELECTIONS``): ``greedy``
    (the argmax, the paper's evaluation) or ``sampled`` (drawn from π). The gate judges a deployment on
    the latest evaluation of the selection it deploys."""
    details: Mapped[dict[str, Any]]
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    model: Mapped[Model] = relationship(back_populates="evaluations")


class TDError(Base):
    """Per-step temporal-difference error of a model on an episode (for the review heatmaps)."""

    __tablename__ = "td_errors"
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"), primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True,
                                            index=True)
    t: Mapped[int] = mapped_column(Integer, primary_key=True)
    td_error: Mapped[float] = mapped_column(Float)


class EpisodeTDSummary(Base):
    """A model's TD errors on an episode summed up: ``mean_abs_td_error`` = mean over its stored steps of
    |δ_t|. Written with the per-step rows (``registry.store_td_errors``), so that sorting the episode list
    by it reads one row per episode rather than every step."""

    __tablename__ = "episode_td_summaries"
    __table_args__ = (Index("ix_episode_td_summaries_model_mean", "model_id", "mean_abs_td_error"),)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"), primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True,
                                            index=True)
    mean_abs_td_error: Mapped[float] = mapped_column(Float)
    n_steps: Mapped[int] = mapped_column(Integer)


class Deployment(Base):
    """History of what the policy endpoint serves; the latest row is the current deployment."""

    __tablename__ = "deployments"
    id: Mapped[int] = mapped_column(primary_key=True)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id"))
    gate: Mapped[str] = mapped_column(String(20), default="passed")
    """How the deployment gate let it through: ``passed`` (its evaluation met the thresholds),
    ``overridden`` (it did not, and someone deployed it anyway, saying why) or ``unchecked`` (deployed
    before the gate existed)."""
    evaluation_id: Mapped[int | None] = mapped_column(ForeignKey("evaluations.id", ondelete="SET NULL"))
    """The evaluation the gate judged (None: the model had none)."""
    gate_report: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    """The gate's verdict at deployment time, with the numbers and thresholds (``registry.GateVerdict``)."""
    override_by: Mapped[str | None] = mapped_column(String(100))
    """Who overrode: the person's name, else the API token's (``no token (authentication off)`` without one)."""
    override_token_id: Mapped[int | None] = mapped_column(Integer)
    """The id of that token (kept as a plain number: the record outlives the token)."""
    override_person_id: Mapped[int | None] = mapped_column(Integer)
    deployed_by: Mapped[str | None] = mapped_column(String(100))
    """Who deployed (as ``override_by``; None before revision 0012)."""
    deployed_by_person_id: Mapped[int | None] = mapped_column(Integer)
    override_reason: Mapped[str | None] = mapped_column(Text)
    """Why: required for an override."""
    selection: Mapped[str] = mapped_column(String(10), default="greedy", server_default="greedy")
    """How the policy endpoint picks each action from the model's π: ``greedy`` or ``sampled``."""
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)

    model: Mapped[Model] = relationship()


class UsedViewerTicket(Base):
    """A viewer ticket that was opened once: tickets are single-use, in every API process (rows go once
    their ticket has expired)."""

    __tablename__ = "used_viewer_tickets"
    nonce: Mapped[str] = mapped_column(String(64), primary_key=True)
    expires_at: Mapped[dt.datetime] = mapped_column(index=True)


class PolicySession(Base):
    """A delivery driven by the policy endpoint; o_{t-1} and a_{t-1} are its last step's."""

    __tablename__ = "policy_sessions"
    id: Mapped[str] = mapped_column(String(36), primary_key=True)
    token_id: Mapped[int | None] = mapped_column(Integer)
    """The API token that opened it (``api_tokens.id``): only that token (or an admin) may read, act on or
    close it. None: opened without a token (authentication off), or before revision 0010."""
    phantom_id: Mapped[str | None] = mapped_column(ForeignKey("phantoms.id"))
    target_x: Mapped[float | None] = mapped_column(Float)
    target_y: Mapped[float | None] = mapped_column(Float)
    """Where the delivery goes, px: a centreline node of its phantom (the session's ``target``, else the
    phantom's own), what an ``observation="target"`` model sees marked. None: no phantom (or before 0011)."""
    robot: Mapped[str | None] = mapped_column(String(200))
    notes: Mapped[str | None] = mapped_column(Text)
    status: Mapped[str] = mapped_column(String(20), default="open")  # open closed
    outcome: Mapped[str | None] = mapped_column(String(20))
    n_steps: Mapped[int] = mapped_column(Integer, default=0)
    episode_id: Mapped[int | None] = mapped_column(ForeignKey("episodes.id"))
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)
    closed_at: Mapped[dt.datetime | None]


class PolicyStep(Base):
    """One served step: what the robot saw and what it was told."""

    __tablename__ = "policy_steps"
    session_id: Mapped[str] = mapped_column(ForeignKey("policy_sessions.id", ondelete="CASCADE"),
                                            primary_key=True)
    t: Mapped[int] = mapped_column(Integer, primary_key=True)
    model_id: Mapped[int | None] = mapped_column(ForeignKey("models.id"))
    action: Mapped[int] = mapped_column(Integer)
    probs: Mapped[list[Any]]
    torque: Mapped[float] = mapped_column(Float)
    safety: Mapped[bool] = mapped_column(Boolean, default=False)
    height: Mapped[int] = mapped_column(Integer)
    width: Mapped[int] = mapped_column(Integer)
    vessel_packed: Mapped[bytes] = mapped_column(LargeBinary)
    wire_packed: Mapped[bytes] = mapped_column(LargeBinary)
    tip_x: Mapped[float | None] = mapped_column(Float)
    tip_y: Mapped[float | None] = mapped_column(Float)
    server_ms: Mapped[float] = mapped_column(Float)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


class BlobJournalEntry(Base):
    """A blob key a batch is storing (``backend/blobs.py``): committed before the put, deleted after the
    batch's rows are committed, or with the blobs no one needs when it fails or is found after a kill."""

    __tablename__ = "blob_journal"
    id: Mapped[int] = mapped_column(primary_key=True)
    batch: Mapped[str] = mapped_column(String(32), index=True)
    key: Mapped[str] = mapped_column(String(64), index=True)
    created_at: Mapped[dt.datetime] = mapped_column(default=utcnow)


BLOB_COLUMNS = (Episode.blob_key, Phantom.mask_blob, Model.checkpoint_blob, Model.config_blob)
"""Every column that holds a blob-store key: a blob is garbage only when none of them names it."""


def blob_referenced(db: Session | Connection, key: str) -> bool:
    """Whether a row names ``key`` (committed rows only, asked on a connection of their own)."""
    return any(db.scalar(select(col).where(col == key).limit(1)) is not None for col in BLOB_COLUMNS)


# ---- model vs human (issue 11, item 1) -----------------------------------------------------------------


class PolicyAction(Base):
    """What a model's policy would have done at step t of an episode: π(·|o_t) over the 10 actions and its
    greedy action, computed by the worker in the TD pass (``casog td``) and stored, never per page view.
    ``agrees``: the greedy action is the recorded a_t (a volunteer's, or what the endpoint sent)."""

    __tablename__ = "policy_actions"
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"), primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True,
                                            index=True)
    t: Mapped[int] = mapped_column(Integer, primary_key=True)
    greedy: Mapped[int] = mapped_column(Integer)
    probs: Mapped[list[Any]]
    """π(a|o_t) for a = 0..9 (6 decimals)."""
    agrees: Mapped[bool] = mapped_column(Boolean)


class EpisodePolicySummary(Base):
    """A model's agreement with an episode's recorded actions: ``agreement`` = share of its steps where the
    greedy action is the recorded one (the episode list sorts by disagreement = 1 − agreement through the
    (model, agreement) index). Written with the per-step rows (``registry.store_policy_actions``)."""

    __tablename__ = "episode_policy_summaries"
    __table_args__ = (Index("ix_episode_policy_summaries_model_agreement", "model_id", "agreement"),)
    model_id: Mapped[int] = mapped_column(ForeignKey("models.id", ondelete="CASCADE"), primary_key=True)
    episode_id: Mapped[int] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"), primary_key=True,
                                            index=True)
    agreement: Mapped[float] = mapped_column(Float)
    n_steps: Mapped[int] = mapped_column(Integer)
    n_disagree: Mapped[int] = mapped_column(Integer)
