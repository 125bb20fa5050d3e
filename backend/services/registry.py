"""The model registry: versions, checkpoints (safetensors + JSON config in the blob store), evaluations,
per-step TD errors and π (model vs human), deployments — and the deployment gate in front of them.

The gate (docs/api.md, "Deployment gate"): a deployment names the phantoms it is for (by default those
of the model's dataset); the model is deployed only if, on each of them, its latest evaluation in the
simulator there shows at least ``min_success`` success with at most ``max_torque_stop_rate`` of the
deliveries ending in a torque stop, over at least ``min_episodes`` deliveries on those phantoms together —
or with an override that says why, recorded with the name and id of the token that gave it.
"""

from __future__ import annotations

import json
import math
import os
import re
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sqlalchemy import delete, func, insert, select
from sqlalchemy.orm import Session, selectinload

from backend import models
from backend.blobs import BlobJournal, BlobStore, blob_batch
from backend.errors import Conflict, InvalidInput, NotFound
from backend.services.people import Who, who
from casog.evaluate import SELECTIONS
from casog.sim.actions import N_ACTIONS
from casog.sim.phantom_sets import HELD_OUT_PHANTOM_SEEDS

if TYPE_CHECKING:
    from backend.settings import Settings

CHECKPOINT = "model.safetensors"
CONFIG = "config.json"


def register(db: Session, blobs: BlobStore, journal: BlobJournal, run_dir: Path, *, name: str, algorithm: str,
             job_id: int | None, dataset_id: int | None, metrics: dict,
             training_hours: float | None) -> models.Model:
    """Store ``run_dir/model.safetensors`` and ``config.json`` as the next version of ``name``."""
    ckpt, cfg = run_dir / CHECKPOINT, run_dir / CONFIG
    for p in (ckpt, cfg):
        if not p.is_file():
            raise InvalidInput(f"the trainer wrote no {p.name} in {run_dir}", field=p.name)
    config_bytes = cfg.read_bytes()
    try:
        config = json.loads(config_bytes)
    except json.JSONDecodeError as e:
        raise InvalidInput(f"{cfg} is not JSON ({e})", field=CONFIG) from None
    with blob_batch(blobs, journal, db) as batch:
        version = (db.scalar(select(func.max(models.Model.version)).where(models.Model.name == name)) or 0) + 1
        row = models.Model(name=name, version=version, algorithm=algorithm, job_id=job_id,
                           dataset_id=dataset_id, checkpoint_blob=batch.put(ckpt.read_bytes()),
                           config_blob=batch.put(config_bytes), config=config if isinstance(config, dict)
                           else {"config": config}, metrics=metrics, training_hours=training_hours)
        db.add(row)
        db.commit()
    return row


def get(db: Session, model_id: int) -> models.Model:
    row = db.get(models.Model, model_id, options=[selectinload(models.Model.evaluations)])
    if row is None:
        raise NotFound(f"model {model_id} not found", field="model_id")
    return row


def list_all(db: Session) -> list[models.Model]:
    return list(db.scalars(select(models.Model).options(selectinload(models.Model.evaluations))
                           .order_by(models.Model.id)))


def label(row: models.Model) -> str:
    return f"{row.name}:v{row.version}"


def materialise(blobs: BlobStore, row: models.Model, root: Path) -> Path:
    """The model folder (``model.safetensors`` + ``config.json``) a policy loads from, written once."""
    folder = root / f"{row.id}-{row.checkpoint_blob[:12]}"
    if (folder / CHECKPOINT).is_file() and (folder / CONFIG).is_file():
        return folder
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=".tmp-"))
    (tmp / CHECKPOINT).write_bytes(blobs.get(row.checkpoint_blob))
    (tmp / CONFIG).write_bytes(blobs.get(row.config_blob))
    try:
        os.replace(tmp, folder)
    except OSError:  # another process materialised it first
        for p in tmp.iterdir():
            p.unlink()
        tmp.rmdir()
    return folder


def add_evaluation(db: Session, model_id: int, result: dict) -> models.Evaluation:
    """Store one results-table row (``casog eval`` JSON: success_rate, backward_steps_mean/std, ...)."""
    def num(key: str) -> float | None:
        v = result.get(key)
        return None if v is None else float(v)

    selection = result.get("selection", "greedy")  # a report from before selections were recorded: greedy
    if selection not in SELECTIONS:
        raise ValueError(f"evaluation selection must be one of {SELECTIONS}, not {selection!r}")
    row = models.Evaluation(
        model_id=model_id, n_episodes=int(result.get("n_episodes", 0)), seeds=list(result.get("seeds", [])),
        selection=selection,
        success_rate=float(result["success_rate"]), backward_steps_mean=num("backward_steps_mean"),
        backward_steps_std=num("backward_steps_std"), episode_reward_mean=float(result["episode_reward_mean"]),
        episode_reward_std=float(result.get("episode_reward_std", 0.0)), training_hours=num("training_hours"),
        torque_stop_rate=num("torque_stop_rate"),
        details={k: v for k, v in result.items() if v is None or isinstance(v, (int, float, str, list, dict, bool))})
    db.add(row)
    db.commit()
    return row


_EPISODE_FILE = re.compile(r"^(\d{6})-")


def store_td_errors(db: Session, model_id: int, per_file: dict[str, list[float]]) -> int:
    """TD errors keyed by exported file name (``<episode id:06d>-<name>.npz``); returns rows stored.

    An episode's earlier TD errors of the same model are replaced (a task that ran twice stores once), and
    so is its summary row (mean |δ| over the steps, ``models.EpisodeTDSummary``: the episode list's sort)."""
    TD, SUM = models.TDError, models.EpisodeTDSummary
    rows, summaries = [], []
    for fname, values in per_file.items():
        m = _EPISODE_FILE.match(Path(fname).name)
        if not m:
            continue
        episode_id = int(m.group(1))
        db.execute(delete(TD).where(TD.model_id == model_id, TD.episode_id == episode_id))
        db.execute(delete(SUM).where(SUM.model_id == model_id, SUM.episode_id == episode_id))
        deltas = [float(v) for v in values]
        rows.extend({"model_id": model_id, "episode_id": episode_id, "t": t, "td_error": v}
                    for t, v in enumerate(deltas))
        if deltas:
            summaries.append({"model_id": model_id, "episode_id": episode_id, "n_steps": len(deltas),
                              "mean_abs_td_error": sum(abs(v) for v in deltas) / len(deltas)})
    if rows:
        db.execute(insert(TD), rows)
        db.execute(insert(SUM), summaries)
    db.commit()
    return len(rows)


def policy_agreement(greedy: list[int], actions: list[int]) -> tuple[float, list[int]]:
    """Agreement of a model with an episode: the share of steps whose greedy action is the recorded a_t,
    and the steps where they differ. ``greedy`` and ``actions`` cover the same steps t = 0..T−1."""
    if len(greedy) != len(actions):
        raise ValueError(f"{len(greedy)} greedy actions for {len(actions)} recorded ones")
    if not actions:
        raise ValueError("no steps to compare")
    disagree = [t for t, (g, a) in enumerate(zip(greedy, actions, strict=True)) if g != a]
    return 1.0 - len(disagree) / len(actions), disagree


def _checked_policy(fname: str, entry: Any) -> tuple[list[int], list[list[float]]]:
    """A file's ``{"greedy": [...], "probs": [[10 floats], ...]}`` from the trainer, checked."""
    if not isinstance(entry, dict) or not isinstance(entry.get("greedy"), list) or not isinstance(
            entry.get("probs"), list):
        raise ValueError(f"{fname}: policy output needs lists 'greedy' and 'probs'")
    greedy, probs = entry["greedy"], entry["probs"]
    if len(greedy) != len(probs):
        raise ValueError(f"{fname}: {len(greedy)} greedy actions but {len(probs)} distributions")
    if not all(isinstance(a, int) and not isinstance(a, bool) and 0 <= a < N_ACTIONS for a in greedy):
        raise ValueError(f"{fname}: a greedy action outside 0..{N_ACTIONS - 1}")
    rows = []
    for p in probs:
        if not isinstance(p, list) or len(p) != N_ACTIONS or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 <= v <= 1
                for v in p):
            raise ValueError(f"{fname}: π must be {N_ACTIONS} probabilities per step")
        rows.append([float(v) for v in p])
    return list(greedy), rows


def store_policy_actions(db: Session, model_id: int, per_file: dict[str, Any]) -> int:
    """π and greedy action per step (the trainer's ``td`` output, ``"policy"``: ``{file: {"greedy": [...],
    "probs": [[...]]}}``, files named as for :func:`store_td_errors`) with the agreement against the
    episode's recorded actions (``models.Step.action``), per step and per episode; returns steps stored.

    Everything is checked before anything is written; an episode's earlier rows of the same model are
    replaced. A file that does not match its episode's recorded steps is an error (``ValueError``)."""
    PA, SUM, S = models.PolicyAction, models.EpisodePolicySummary, models.Step
    rows, summaries, episode_ids = [], [], []
    for fname, entry in per_file.items():
        m = _EPISODE_FILE.match(Path(fname).name)
        if not m:
            continue
        episode_id = int(m.group(1))
        greedy, probs = _checked_policy(fname, entry)
        if not greedy:
            continue  # an episode without a step has nothing to compare
        actions = list(db.scalars(select(S.action).where(S.episode_id == episode_id, S.action.is_not(None))
                                  .order_by(S.t)))
        if not actions and db.get(models.Episode, episode_id) is None:
            continue  # deleted meanwhile
        try:
            agreement, disagree = policy_agreement(greedy, actions)
        except ValueError as e:
            raise ValueError(f"{fname} (episode {episode_id}): {e}") from e
        wrong = set(disagree)
        episode_ids.append(episode_id)
        rows.extend({"model_id": model_id, "episode_id": episode_id, "t": t, "greedy": g, "probs": p,
                     "agrees": t not in wrong} for t, (g, p) in enumerate(zip(greedy, probs, strict=True)))
        summaries.append({"model_id": model_id, "episode_id": episode_id, "agreement": agreement,
                          "n_steps": len(actions), "n_disagree": len(disagree)})
    for episode_id in episode_ids:
        db.execute(delete(PA).where(PA.model_id == model_id, PA.episode_id == episode_id))
        db.execute(delete(SUM).where(SUM.model_id == model_id, SUM.episode_id == episode_id))
    if rows:
        db.execute(insert(PA), rows)
        db.execute(insert(SUM), summaries)
    db.commit()
    return len(rows)


def current_deployment(db: Session) -> models.Deployment | None:
    return db.scalar(select(models.Deployment).order_by(models.Deployment.id.desc()).limit(1))


# ---- the deployment gate ------------------------------------------------------------------------------


@dataclass(frozen=True)
class GateThresholds:
    """``CASOG_DEPLOY_MIN_SUCCESS``, ``CASOG_DEPLOY_MAX_TORQUE_STOP_RATE``, ``CASOG_DEPLOY_MIN_EPISODES``."""

    min_success: float
    max_torque_stop_rate: float
    min_episodes: int

    @classmethod
    def from_settings(cls, s: Settings) -> GateThresholds:
        return cls(s.deploy_min_success, s.deploy_max_torque_stop_rate, s.deploy_min_episodes)


@dataclass(frozen=True)
class PhantomFigures:
    """A model's figures on one phantom, from one evaluation (:func:`phantom_figures`)."""

    phantom: str
    evaluation_id: int
    n_episodes: int
    success_rate: float
    torque_stop_rate: float | None
    """None: the evaluation recorded none (evaluated before it was recorded)."""


@dataclass(frozen=True)
class GateVerdict:
    """What the gate says of a model on the phantoms of a deployment: ``pass``, ``fail`` (``reasons`` say
    which threshold on which phantom, with the numbers) or ``not_evaluated`` (on none of them).

    ``n_episodes``, ``success_rate`` and ``torque_stop_rate`` are over the deliveries on all the phantoms
    together; ``per_phantom`` holds each evaluated phantom's own figures, the ones judged."""

    status: str
    reasons: list[str]
    thresholds: GateThresholds
    evaluation_id: int | None = None
    """The latest of the evaluations judged (each phantom's own is in ``per_phantom``)."""
    n_episodes: int | None = None
    success_rate: float | None = None
    torque_stop_rate: float | None = None
    selection: str = "greedy"
    """Which evaluations it judged: those whose actions were chosen as the deployment would choose them."""
    phantoms: list[str] = field(default_factory=lambda: [DEFAULT_PHANTOM])
    """The phantoms the deployment is for: the ones judged."""
    per_phantom: list[PhantomFigures] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return self.status == "pass"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass(frozen=True)
class GateDecision:
    """How a deployment gets through the gate: the columns of its ``deployments`` row."""

    gate: str  # passed | overridden
    verdict: GateVerdict
    override_by: str | None = None
    override_token_id: int | None = None
    override_reason: str | None = None
    deployed_by: Who | None = None
    """Who deploys (:func:`backend.services.people.who`); an override is theirs too."""
    record: dict[str, Any] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "record", {
            "gate": self.gate, "evaluation_id": self.verdict.evaluation_id, "gate_report": self.verdict.as_dict(),
            "override_by": self.override_by, "override_token_id": self.override_token_id,
            "override_reason": self.override_reason, "selection": self.verdict.selection,
            "deployed_by": None if self.deployed_by is None else self.deployed_by.name,
            "deployed_by_person_id": None if self.deployed_by is None else self.deployed_by.person_id,
            "override_person_id": (self.deployed_by.person_id if self.gate == "overridden" and self.deployed_by
                                   else None)})


class GateRefused(Conflict):
    """409: the model does not pass the gate and no override reason was given; the body carries the verdict."""

    code = "deployment_gate"

    def __init__(self, message: str, verdict: GateVerdict):
        super().__init__(message, field="override_reason")
        self.verdict = verdict

    def body(self) -> dict:
        out = super().body()
        out["error"]["gate"] = self.verdict.as_dict()
        return out


def _pct(x: float) -> str:
    return f"{100 * x:.1f} %"


def _with(selection: str) -> str:
    """How a gate message names a selection: nothing for greedy (the default), " with sampled actions",
    " with per-control-mode actions"."""
    return {"greedy": "", "controls": " with per-control-mode actions"}.get(selection, f" with {selection} actions")


PHANTOM_SETS = ("default", "seen", "held-out")
"""Where an evaluation's deliveries ran, read off the phantoms its report names (``details.phantoms``): the
default phantom (none named: every evaluation from before phantom sets), the fixed held-out list no
training set holds (``casog.sim.phantom_sets.HELD_OUT_PHANTOM_SEEDS``), or the phantoms of the
model's dataset, whatever they are (``seen``: any other list)."""

HELD_OUT_IDS = [f"generated-{s}" for s in HELD_OUT_PHANTOM_SEEDS]


def phantom_set(ev: models.Evaluation) -> str:
    named = evaluated_phantoms(ev)
    return "default" if not named else "held-out" if named == HELD_OUT_IDS else "seen"


def evaluated_phantoms(ev: models.Evaluation) -> list[str]:
    """The phantoms' ids of an evaluation on many phantoms (the report's ``phantoms``); [] for one."""
    return list((ev.details or {}).get("phantoms") or [])


DEFAULT_PHANTOM = "default"
"""The id of the shipped phantom (``Phantom.default()``): where an evaluation that names no phantoms ran."""


def _deliveries(entry: dict) -> list[dict]:
    d = entry.get("deliveries")
    return [x for x in d if isinstance(x, dict)] if isinstance(d, list) else []


def phantom_figures(ev: models.Evaluation) -> dict[str, PhantomFigures]:
    """The model's figures on each phantom an evaluation ran on, by phantom id: the report's own for one
    that names no phantoms (the default phantom), else each phantom's from its ``per_seed`` results
    (success over its deliveries; torque stops counted from their outcomes). A phantom named without
    per-seed results is left out (its figures are unknown), unless it is the only one named."""
    named = evaluated_phantoms(ev)
    if not named or (len(named) == 1 and not (ev.details or {}).get("per_seed")):
        pid = named[0] if named else DEFAULT_PHANTOM
        return {pid: PhantomFigures(pid, ev.id, ev.n_episodes, ev.success_rate, ev.torque_stop_rate)}
    per_seed = [r for r in (ev.details or {}).get("per_seed") or [] if isinstance(r, dict)]
    out: dict[str, PhantomFigures] = {}
    for pid in named:
        rows = [r for r in per_seed if r.get("phantom") == pid]
        if not rows:
            continue
        sizes = [len(_deliveries(r)) or max(1, ev.n_episodes // max(1, len(per_seed))) for r in rows]
        n = sum(sizes)
        success = sum(float(r.get("success_rate") or 0.0) * k for r, k in zip(rows, sizes, strict=True)) / n
        ends = [d.get("outcome") for r in rows for d in _deliveries(r)]
        if ends and len(ends) == n:
            torque: float | None = ends.count("torque") / n
        else:  # no outcomes to count: none anywhere is none here; otherwise unknown
            torque = 0.0 if ev.torque_stop_rate == 0.0 else None
        out[pid] = PhantomFigures(pid, ev.id, n, success, torque)
    return out


def latest_on_phantom(row: models.Model, phantom: str, selection: str = "greedy") -> PhantomFigures | None:
    """The model's figures on ``phantom`` from its latest evaluation with ``selection``'s actions that ran
    there (on any phantom set: the default one, its dataset's, the held-out list)."""
    for ev in sorted((e for e in row.evaluations if e.selection == selection), key=lambda e: e.id, reverse=True):
        fig = phantom_figures(ev).get(phantom)
        if fig is not None:
            return fig
    return None


def judge(row: models.Model, limits: GateThresholds, selection: str = "greedy",
          phantoms: list[str] | None = None) -> GateVerdict:
    """The gate's verdict on a model for a deployment to ``phantoms`` (default: the default phantom) with
    ``selection``'s actions (each training job evaluates each ``CASOG_EVAL_SELECTIONS``): a deployment
    that samples is judged on sampled deliveries, one that takes the argmax on greedy ones, and on each
    phantom on the model's latest evaluation there (:func:`latest_on_phantom`): success and torque stops
    phantom by phantom, the number of deliveries over all of them together. A phantom the model was never
    evaluated on fails it. The callers pass the phantoms: :func:`deployment_phantoms`."""
    where = list(dict.fromkeys(phantoms or [DEFAULT_PHANTOM]))
    figs = {p: latest_on_phantom(row, p, selection) for p in where}
    seen = [f for f in figs.values() if f is not None]
    reasons = [f"the model has no evaluation in the simulator{_with(selection)} on phantom {p!r}"
               for p, f in figs.items() if f is None]
    if not seen:
        return GateVerdict("not_evaluated", reasons, limits, selection=selection, phantoms=where)
    n = sum(f.n_episodes for f in seen)
    if n < limits.min_episodes:
        on = f"phantom {seen[0].phantom!r}" if len(seen) == 1 else f"the {len(seen)} phantoms"
        reasons.append(f"{n} evaluated deliveries on {on} < {limits.min_episodes} (CASOG_DEPLOY_MIN_EPISODES)")
    for f in seen:
        if not f.success_rate >= limits.min_success:  # NaN fails too
            reasons.append(f"on phantom {f.phantom!r}: success rate {_pct(f.success_rate)} < "
                           f"{_pct(limits.min_success)} (CASOG_DEPLOY_MIN_SUCCESS)")
        if f.torque_stop_rate is None or not math.isfinite(f.torque_stop_rate):
            reasons.append(f"on phantom {f.phantom!r}: the evaluation recorded no torque-stop rate (evaluated "
                           "before it was recorded)")
        elif f.torque_stop_rate > limits.max_torque_stop_rate:
            reasons.append(f"on phantom {f.phantom!r}: torque stops in {_pct(f.torque_stop_rate)} of deliveries > "
                           f"{_pct(limits.max_torque_stop_rate)} (CASOG_DEPLOY_MAX_TORQUE_STOP_RATE)")
    success = sum(f.success_rate * f.n_episodes for f in seen) / max(1, n)
    torques = [f.torque_stop_rate for f in seen]
    torque = None if any(t is None for t in torques) else sum(t * f.n_episodes for t, f in zip(torques, seen, strict=True)) / max(1, n)
    return GateVerdict("fail" if reasons else "pass", reasons, limits, max(f.evaluation_id for f in seen), n, success,
                       torque, selection, where, seen)


def deployment_phantoms(db: Session, row: models.Model) -> list[str]:
    """Where a deployment of ``row`` that names no phantoms is for: the phantoms of the model's dataset
    (the ones it was trained on: "seen"); the default phantom for a model without a dataset."""
    from backend.services import datasets

    return (datasets.phantom_ids(db, [row.dataset_id]).get(row.dataset_id) if row.dataset_id is not None
            else None) or [DEFAULT_PHANTOM]


def deployed_for(dep: models.Deployment) -> list[str]:
    """The phantoms a recorded deployment is for: the ones its gate judged; the default phantom for a
    deployment from before deployments named phantoms (their gate judged the default phantom only)."""
    return list((dep.gate_report or {}).get("phantoms") or [DEFAULT_PHANTOM])


def deployment_phantoms_of(db: Session, rows: list[models.Model]) -> dict[int, list[str]]:
    """:func:`deployment_phantoms` of many models at once, by model id."""
    from backend.services import datasets

    by_dataset = datasets.phantom_ids(db, [r.dataset_id for r in rows if r.dataset_id is not None])
    return {r.id: by_dataset.get(r.dataset_id) or [DEFAULT_PHANTOM] for r in rows}


def require_registered(db: Session, phantoms: list[str] | None) -> None:
    """Raise :class:`NotFound` (404, field ``phantoms``) naming the first of ``phantoms`` not registered."""
    if phantoms:
        missing = sorted(set(phantoms) - set(db.scalars(select(models.Phantom.id).where(models.Phantom.id.in_(phantoms)))))
        if missing:
            raise NotFound(f"phantom {missing[0]!r} is not registered", field="phantoms")


def decide(db: Session, model_id: int, limits: GateThresholds, token: models.ApiToken | None,
           override_reason: str | None, selection: str = "greedy",
           phantoms: list[str] | None = None) -> GateDecision:
    """Let a deployment to ``phantoms`` (default: :func:`deployment_phantoms`) with ``selection``'s actions
    through the gate, or raise :class:`GateRefused` (409) with the verdict; a phantom that is not registered
    is :class:`NotFound` (404).

    A model that fails (or has no evaluation) goes through only with ``override_reason``; the decision
    then names who gave it (``people.who``: the person, else the token's name; and the token's id). Every
    decision names who deploys."""
    row = get(db, model_id)
    require_registered(db, phantoms)
    verdict = judge(row, limits, selection, phantoms or deployment_phantoms(db, row))
    by = who(token)
    if verdict.passed:
        return GateDecision("passed", verdict, deployed_by=by)
    reason = (override_reason or "").strip()
    if not reason:
        why = "; ".join(verdict.reasons)
        raise GateRefused(f"{label(row)}{_with(selection)} does not pass the deployment gate: {why}. To deploy it anyway, send "
                          "an override_reason (who overrides and why is recorded and shown).", verdict)
    return GateDecision("overridden", verdict, override_by=by.name, override_token_id=by.token_id,
                        override_reason=reason, deployed_by=by)


def overrides(db: Session, model_ids: list[int] | None = None) -> dict[int, dict[str, models.Deployment]]:
    """The latest overriding deployment of each model (of ``model_ids``, or of all), per selection."""
    q = select(models.Deployment).where(models.Deployment.gate == "overridden")
    if model_ids is not None:
        q = q.where(models.Deployment.model_id.in_(model_ids))
    out: dict[int, dict[str, models.Deployment]] = {}
    for d in db.scalars(q.order_by(models.Deployment.id)):
        out.setdefault(d.model_id, {})[d.selection] = d
    return out


def record_deployment(db: Session, model_id: int, decision: GateDecision) -> models.Deployment:
    """A deployments row, with how it got through the gate (:func:`decide`)."""
    row = models.Deployment(model_id=model_id, **decision.record)
    db.add(row)
    db.commit()
    db.refresh(row)
    return row
