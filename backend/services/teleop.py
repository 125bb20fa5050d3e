"""Browser teleoperation: drive the simulator from a page and keep the delivery as a demonstration.

Stateless by design: the page keeps the delivery as ``(phantom_id, seed, actions)`` and every request
replays the env from the seed through the actions (the env is deterministic under a seed and runs far
above 10k steps/s, so a 200-step replay costs milliseconds). Any API process can answer any request,
and nothing is stored until the operator saves.

The rollout and the episode are the library's (:func:`casog.demos.generate.record_episode`, the same
path the synthetic volunteers' demonstrations take); a save hands the episode to
:func:`backend.services.uploads.ingest_episodes`, so it is checked with the rules an upload passes and
stored the same way, all or nothing.

Controls, as the paper's data collection ("Offline data collection"): the left stick's up/down is
forward/backward translation, the right stick's left/right is clockwise/counterclockwise rotation, R2
held makes the rotation fast. The keyboard emulates the sticks (:func:`sticks_for_keys`), and
:func:`action_for_sticks` is the one mapping onto the library's action table.

"Demonstrate here" (issue 11 item 4): a delivery may start at a stored state — step ``t`` of a stored
episode — instead of the seed's start (``start`` on every request, :func:`start_of`). The simulator is
put there by replaying that episode's first ``t`` actions from its seed
(``reset(options={"start_actions": ...})``, ``docs/simulator.md``), checked against the tip the episode
stored at ``t``; the saved demonstration holds only the volunteer's own actions, from that state on, and
keeps where it started (``start_episode_id``/``start_t`` on its row, ``start`` in its meta).

Targets (issue 29): a delivery goes to the phantom's own target, or to ``target`` ([x, y] px, snapped to
the nearest centreline node: ``reset(options={"target": ...})``, :meth:`Phantom.with_target`); the saved
episode keeps it as ``meta.target`` (written by :func:`~casog.demos.generate.record_episode` whenever it is
not the phantom's own). A delivery from a stored state goes, unless told otherwise, where that state's
episode went.
"""

from __future__ import annotations

import base64
import datetime as dt
import hashlib
import json
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from backend import models
from backend.blobs import BlobJournal, BlobStore
from backend.errors import Conflict, InvalidInput, NotFound
from backend.schemas.operators import OperatorCreate
from backend.schemas.sessions import SessionCreate
from backend.schemas.teleop import (
    TELEOP_MAX_ACTIONS,
    TeleopControls,
    TeleopInput,
    TeleopSave,
    TeleopStart,
    TeleopState,
    TeleopStep,
)
from backend.services import hotspots, people, phantoms, uploads
from casog.data.episode import Episode
from casog.demos.generate import record_episode
from casog.sim.actions import ACTION_NAMES, ACTIONS, action_index
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.phantom import Phantom, PhantomError
from casog.sim.physics import SimParams

CONTROL_PERIOD_S = 0.5  # the paper's control period: the page polls the gamepad once per period
DEADZONE = 0.35  # |stick| at or below this counts as centred (worn sticks rest up to ~0.2 off centre)
SOURCE = "browser-teleop"  # episode meta "source" of teleoperated deliveries
ROBOT = "simulator casog/GuidewireDelivery-v0"

# KeyboardEvent.key values (lower-cased) that stand for a stick direction or R2
FORWARD_KEYS = ("arrowup", "w")
BACKWARD_KEYS = ("arrowdown", "s")
LEFT_KEYS = ("arrowleft", "a")
RIGHT_KEYS = ("arrowright", "d")
FAST_KEYS = ("shift",)


@dataclass(frozen=True)
class Sticks:
    left_y: float  # gamepad axes[1]: -1 up (forward) .. +1 down (backward)
    right_x: float  # gamepad axes[2]: -1 left (clockwise) .. +1 right (counterclockwise)
    r2: bool  # buttons[7] held: fast rotation


def action_for_sticks(left_y: float, right_x: float, r2: bool, deadzone: float = DEADZONE) -> int | None:
    """The action index for a gamepad sample, or ``None`` while the left stick rests in the deadzone.

    Left stick up (``left_y < 0``) is forward, down backward; right stick left is clockwise (+), right
    counterclockwise (−), as in the paper; R2 makes it fast. The action space has no rotation without
    translation (rotation acts only while translating), so the left stick alone decides whether a step
    is taken.
    """
    if abs(left_y) <= deadzone:
        return None
    translation = 1 if left_y < 0 else -1
    rotation = 0 if abs(right_x) <= deadzone else (1 if right_x < 0 else -1) * (2 if r2 else 1)
    return action_index(translation, rotation)


def sticks_for_keys(keys: Iterable[str]) -> Sticks:
    """The keyboard as a gamepad: ArrowUp/W push the left stick up, ArrowDown/S down, ArrowLeft/A and
    ArrowRight/D the right stick left/right, Shift is R2. Opposite keys held together cancel."""
    held = {k.lower() for k in keys}

    def axis(negative: tuple[str, ...], positive: tuple[str, ...]) -> float:
        return float(bool(held.intersection(positive))) - float(bool(held.intersection(negative)))

    return Sticks(axis(FORWARD_KEYS, BACKWARD_KEYS), axis(LEFT_KEYS, RIGHT_KEYS), bool(held.intersection(FAST_KEYS)))


def action_for_input(inp: TeleopInput, deadzone: float = DEADZONE) -> int | None:
    """A control sample of the page (held keys, or the gamepad's sticks and R2) -> action index or None."""
    s = sticks_for_keys(inp.keys) if inp.device == "keyboard" else Sticks(inp.left_y, inp.right_x, inp.r2)
    return action_for_sticks(s.left_y, s.right_x, s.r2, deadzone)


def controls() -> TeleopControls:
    """What the page needs to know: the control period, the deadzone, the action table and the keys."""
    keys = {k: role for role, ks in (("forward", FORWARD_KEYS), ("backward", BACKWARD_KEYS),
                                     ("rotate clockwise", LEFT_KEYS), ("rotate counterclockwise", RIGHT_KEYS),
                                     ("fast rotation (held)", FAST_KEYS)) for k in ks}
    return TeleopControls(
        control_period_s=CONTROL_PERIOD_S, deadzone=DEADZONE, max_steps=SimParams().max_steps,
        max_actions=TELEOP_MAX_ACTIONS,
        actions=[{"index": a.index, "name": a.name, "translation": a.translation, "rotation": a.rotation}
                 for a in ACTIONS],
        keys=keys)


# ----------------------------------------------------------------------------- replay
@dataclass(frozen=True)
class Start:
    """A stored state to start at, checked: step ``t`` of episode ``episode_id``, reached by replaying
    ``actions`` (its first ``t``) from ``seed``, where the episode stored its tip at ``tip``."""

    episode_id: int
    t: int
    seed: int
    actions: list[int]
    tip: tuple[float, float]
    target: tuple[float, float] | None = None  # the episode's meta.target (None: the phantom's own)


TIP_TOLERANCE_PX = 1e-3  # the stored tip is float32: a replay that reaches it agrees to about 1e-5 px


def start_of(db: Session, phantom_id: str, seed: int, start: TeleopStart) -> Start:
    """Check that the simulator can be put at ``start`` on ``phantom_id`` with ``seed``: the episode is on
    that phantom, carries that simulator seed, and ``t`` is one of its steps with an action. Whether the
    replay reaches the stored tip is checked by :func:`replay`."""
    row = db.get(models.Episode, start.episode_id)
    if row is None:
        raise NotFound(f"episode {start.episode_id} does not exist", field="start.episode_id")
    if row.phantom_id != phantom_id:
        raise InvalidInput(f"episode {row.id} was recorded on phantom {row.phantom_id!r}, not {phantom_id!r}",
                           field="phantom_id")
    why = hotspots.replayable(row, start.t)
    if why is not None:
        raise Conflict(f"the simulator cannot be put at step {start.t} of episode {row.id}: {why}",
                       field="start.episode_id" if hotspots.simulator_seed(row) is None else "start.t")
    if seed != row.meta["seed"]:
        raise InvalidInput(f"episode {row.id} was recorded with seed {row.meta['seed']}: send that seed to start "
                           "at one of its states", field="seed")
    steps = db.execute(select(models.Step.t, models.Step.action, models.Step.tip_x, models.Step.tip_y)
                       .where(models.Step.episode_id == row.id, models.Step.t <= start.t)
                       .order_by(models.Step.t)).all()
    tip = (float(steps[-1].tip_x), float(steps[-1].tip_y))
    target = row.meta.get("target")
    return Start(row.id, start.t, seed, [int(s.action) for s in steps[:-1]], tip,
                 None if target is None else (float(target[0]), float(target[1])))


def target_of(phantom: Phantom, target: Sequence[float] | None, start: Start | None = None,
              field: str = "target") -> tuple[float, float] | None:
    """The (x, y) a delivery on ``phantom`` goes to: ``target``, else the start's episode's, else None (the
    phantom's own). One the phantom cannot take (:meth:`Phantom.with_target`: a path too short or
    unconnected) is an :class:`InvalidInput` naming ``field``."""
    if target is None and start is not None:
        target = start.target
    if target is None:
        return None
    xy = (float(target[0]), float(target[1]))
    try:
        phantom.with_target(xy)
    except PhantomError as e:
        raise InvalidInput(f"phantom {phantom.id!r} cannot take the target {list(xy)}: {e}", field=field) from None
    return xy


def replay(phantom: Phantom, seed: int, actions: Sequence[int], meta: dict | None = None,
           start: Start | None = None, target: tuple[float, float] | None = None,
           ) -> tuple[GuidewireDeliveryEnv, Episode]:
    """The env after ``actions`` from ``reset(seed=seed)`` (or from ``start``), going to ``target`` (None:
    the phantom's own; :func:`target_of` checks it), and the delivery recorded as an episode.

    Raises :class:`Conflict` (naming the first action that cannot be applied) when the delivery ends
    before the last action: an ended delivery takes no more actions; and when ``start`` does not replay
    to the tip its episode stored (recorded with other simulator parameters, or outside the simulator).
    """
    env = GuidewireDeliveryEnv(phantom)
    queue = iter(actions)
    options = {**({} if start is None else {"start_actions": start.actions}),
               **({} if target is None else {"target": target})}
    try:
        episode = record_episode(env, lambda _obs: next(queue, None), seed, meta or {}, options=options or None)
    except ValueError as e:  # the start's own actions end the delivery: not a simulator episode
        raise Conflict(f"episode {start.episode_id} does not replay in this simulator to step {start.t}: {e}",
                       field="start.episode_id") from None
    if start is not None and not np.allclose(episode.tip[0], start.tip, rtol=0, atol=TIP_TOLERANCE_PX):
        x, y = (float(v) for v in episode.tip[0])
        raise Conflict(f"episode {start.episode_id} does not replay in this simulator to step {start.t}: its tip "
                       f"there was ({start.tip[0]:.2f}, {start.tip[1]:.2f}), the replay's is ({x:.2f}, {y:.2f}) "
                       "(recorded with other simulator parameters or software)", field="start.episode_id")
    if episode.length < len(actions):
        t = episode.length
        raise Conflict(f"the delivery ended at step {t} ({episode.meta['outcome']}): action {t} and later "
                       "cannot be applied", field=f"actions.{t}")
    return env, episode


def frame_data_url(env: GuidewireDeliveryEnv) -> str:
    """The env's camera frame as a PNG data URL (140×140; the page scales it up, pixelated)."""
    rgb = env.render_frame()  # rendered after the last step, so it never changes the rollout
    ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]))
    assert ok
    return "data:image/png;base64," + base64.b64encode(png.tobytes()).decode()


def _state(phantom_id: str, seed: int, env: GuidewireDeliveryEnv, ep: Episode, appended: int | None,
           note: str | None, start: Start | None = None) -> TeleopState:
    done = bool(ep.terminated or ep.truncated)
    t = ep.length
    return TeleopState(
        phantom_id=phantom_id, seed=seed, actions=[int(a) for a in ep.actions], appended=appended, note=note,
        step=t, max_steps=env.params.max_steps, last_action_name=ACTION_NAMES[int(ep.actions[-1])] if t else None,
        reward=float(ep.rewards[-1]) if t else None, total_reward=ep.total_reward, torque=float(ep.torque[-1]),
        tip_x=float(ep.tip[-1, 0]), tip_y=float(ep.tip[-1, 1]), on_path=bool(ep.on_path[-1]),
        terminated=bool(ep.terminated), truncated=bool(ep.truncated), done=done,
        outcome=ep.meta["outcome"] if done else None, frame=frame_data_url(env),
        start=None if start is None else TeleopStart(episode_id=start.episode_id, t=start.t),
        target=env.target, own_target=env.phantom.target_node == env.base_phantom.target_node)


def step(db: Session, blobs: BlobStore, body: TeleopStep) -> TeleopState:
    """Replay the delivery (plus the requested action, if any) and describe where it stands."""
    if body.action is not None and body.input is not None:
        raise InvalidInput("send either an action or a control input, not both", field="input")
    appended, note = body.action, None
    if body.input is not None:
        appended = action_for_input(body.input)
        if appended is None:
            note = ("no step: push the left stick (or press ArrowUp/ArrowDown) — rotation acts only while "
                    "translating")
    actions = [*body.actions, *([] if appended is None else [appended])]
    phantom = phantoms.load(db, blobs, body.phantom_id)
    start = None if body.start is None else start_of(db, body.phantom_id, body.seed, body.start)
    env, ep = replay(phantom, body.seed, actions, start=start, target=target_of(phantom, body.target, start))
    return _state(body.phantom_id, body.seed, env, ep, appended, note, start)


# ----------------------------------------------------------------------------- save
def operator_for(token: models.ApiToken | None, operator_id: str | None) -> str:
    """Whose demonstration this is: the signed-in person (else the token's name, ``people.who``); without a
    token (authentication off) the ``operator_id`` of the body, which is then required."""
    if token is not None:
        name = people.who(token).name
        if operator_id is not None and operator_id != name:
            raise InvalidInput(f"signed in as {name!r}: leave operator_id out or give {name!r}",
                               field="operator_id")
        return name
    if operator_id is None:
        raise InvalidInput("authentication is off and no token was sent: give operator_id (who operated)",
                           field="operator_id")
    return operator_id


def _input_device(devices: list[str] | None) -> str:
    kinds = sorted(set(devices or []))
    return kinds[0] if len(kinds) == 1 else "mixed" if kinds else "unknown"


def save(db: Session, blobs: BlobStore, journal: BlobJournal, limits: uploads.Limits, body: TeleopSave,
         operator: str, by: people.Who | None = None) -> uploads.Stored:
    """Replay the delivery and store it as a demonstration session of ``operator`` (one episode, with
    the env's rewards, tip, torque and on-path flags); nothing is stored unless all of it is."""
    if body.devices is not None and len(body.devices) != len(body.actions):
        raise InvalidInput(f"{len(body.devices)} devices for {len(body.actions)} actions: give one per action",
                           field="devices")
    phantom = phantoms.load(db, blobs, body.phantom_id)
    start = None if body.start is None else start_of(db, body.phantom_id, body.seed, body.start)
    target = target_of(phantom, body.target, start)
    now = dt.datetime.now(dt.UTC)
    # Named by content, not by the clock: a retried save stores nothing new and answers the same ids.
    where = ([] if start is None else [start.episode_id, start.t]) + ([] if target is None else [list(target)])
    digest = hashlib.sha256(json.dumps([body.actions, body.devices, body.undos, *where]).encode()).hexdigest()[:10]
    begun = "" if start is None else f"-from{start.episode_id}t{start.t}"
    name = re.sub(r"[^A-Za-z0-9_-]+", "-",
                  f"teleop-{operator}-{body.phantom_id}-s{body.seed}{begun}-{digest}").strip("-")
    meta = {"operator_id": operator, "name": name, "date": now.date().isoformat(), "source": SOURCE,
            "input_device": _input_device(body.devices), "step_devices": body.devices,
            "control_period_s": CONTROL_PERIOD_S, "undos": body.undos}
    if start is not None:
        meta["start"] = {"episode_id": start.episode_id, "t": start.t, "tip": list(start.tip)}
    _, ep = replay(phantom, body.seed, body.actions, meta, start, target)
    session_meta = SessionCreate(operator=OperatorCreate(anon_id=operator), phantom_id=body.phantom_id,
                                 date=now.date(), robot=ROBOT, notes=body.notes)
    return uploads.ingest_episodes(db, blobs, journal, session_meta, [ep], [f"{name}.npz"], limits,
                                   kind="demonstration", start=None if start is None else (start.episode_id, start.t),
                                   by=by)
