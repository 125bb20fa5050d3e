"""The robot bridge: runs deliveries through the platform's policy endpoint (``docs/bridge-contract.md``).

Every control step the bridge reads the robot (camera frame, measured motor torque), posts them to
``/api/v1/policy/sessions/{id}/act`` and executes the answered action. The robot is anything that
implements :class:`RobotDriver`; :class:`SimulatedRobot` (the default of ``casog bridge``) is the
simulator standing in for it. One delivery::

    open session ─▶ reset ─▶ [ post o_t ─▶ answer a_t ─▶ apply a_t ] ... ─▶ post o_T ─▶ stop ─▶ close(outcome)

- the robot ends the delivery itself (``Reading.ended``: success, exit, torque, truncated), or
- the server raises the safety flag: the bridge executes the retract it answers, then stops, with the
  outcome ``torque``, or
- ``max_steps`` actions were executed: outcome ``truncated``.

The last observation (after the last executed action) is posted too, its answer not executed, so the
stored episode holds the delivery's final state. On Ctrl-C, an HTTP error or a driver error the robot
is stopped first, then the session is closed as ``aborted`` when the server can be reached.

The library never imports the service: this module speaks HTTP only (``httpx``, from the ``server``
extra, imported when a client is made).
"""

from __future__ import annotations

import importlib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    import httpx

    from casog.sim.phantom import Phantom

API_PREFIX = "/api/v1"
ROBOT_OUTCOMES = ("success", "exit", "torque", "truncated")
"""What a driver may report in ``Reading.ended``: the episode outcomes a robot can detect itself."""
ABORTED = "aborted"
"""The outcome a delivery interrupted by Ctrl-C or an error is closed with (``stopped`` is an
operator's deliberate end)."""


@dataclass
class Reading:
    """What the robot reports after a reset or an action."""

    frame: np.ndarray
    """The top camera's RGB frame, (H, W, 3) uint8; the server resizes it to the model's 140×140."""
    torque: float
    """The measured motor torque, in the units the server's ``CASOG_TORQUE_THRESHOLD`` is calibrated in."""
    tip: tuple[float, float] | None = None
    """The tip position in pixels (x, y) when the driver knows it (the simulator does; a tip tracker
    could). Optional: with it the server recomputes the delivery's rewards on a registered phantom."""
    ended: str | None = None
    """Set when the robot itself ended the delivery, to one of :data:`ROBOT_OUTCOMES` (its own torque
    interlock, the target reached, the wire out of the model, its own step limit); else None."""


@runtime_checkable
class RobotDriver(Protocol):
    """What a robot's driver implements for ``casog bridge --driver module:Class``.

    The bridge calls ``reset()`` once per delivery, then ``apply(action)`` once per control step, and
    ``stop()`` whenever the delivery ends — normally, on the safety flag, on Ctrl-C or on an error —
    before anything else happens. ``close()`` is called once, after the last delivery.

    Actions are the indices of ``casog.sim.actions.ACTIONS``: ``5·b + r`` with b ∈ {0 forward,
    1 backward} and r ∈ {0 none, 1 slow CW, 2 fast CW, 3 slow CCW, 4 fast CCW}. The paper holds each
    command for 0.5 s; ``apply`` returns when the command is done.

    The driver keeps the robot's own hard limits (torque, travel): the server's safety flag is advice,
    not an interlock. When a limit trips, the driver stops the motion and reports it in ``ended``.
    """

    def reset(self) -> Reading:
        """Bring the robot to the start of a delivery (the operator may be asked to) and read it."""
        ...

    def apply(self, action: int) -> Reading:
        """Execute one action (held for the control period) and read the robot after it."""
        ...

    def stop(self) -> None:
        """Stop all motion now. Called at the end of every delivery; must be safe to call twice."""
        ...

    def close(self) -> None:
        """Release the hardware."""
        ...


class SimulatedRobot:
    """The simulator as the robot: ``casog/GuidewireDelivery-v0`` seen through its top camera.

    ``phantom``: a :class:`~casog.sim.phantom.Phantom`, or ``"default"``, or a phantom ``.json`` path
    (its ``.png`` mask beside it). Delivery ``k`` is reset with ``seed + k``, so a run is reproducible.
    ``target``: an (x, y) point the deliveries go to (its nearest centreline node; ``None``: the phantom's
    own), as the session is told (:func:`run_delivery`'s ``target``), so that the simulator ends a
    delivery on the success the server scores.
    ``sim_params``: any :class:`~casog.sim.physics.SimParams` field (e.g. ``branch_noise_deg=0``).
    """

    def __init__(self, phantom: Phantom | str = "default", seed: int = 0,
                 target: tuple[float, float] | None = None, **sim_params: Any):
        from casog.sim.env import GuidewireDeliveryEnv

        self.env = GuidewireDeliveryEnv(load_phantom(phantom), **sim_params)
        self.target = None if target is None else (float(target[0]), float(target[1]))
        self.seed = seed
        self.deliveries = 0
        self.stops = 0
        self.rewards: list[float] = []
        """The simulator's rewards of the current delivery (a robot does not know its own)."""

    @property
    def phantom_id(self) -> str:
        return self.env.phantom.id

    def reset(self) -> Reading:
        options = None if self.target is None else {"target": self.target}
        _, info = self.env.reset(seed=self.seed + self.deliveries, options=options)
        self.deliveries += 1
        self.rewards = []
        return self._read(info, None)

    def apply(self, action: int) -> Reading:
        _, r, terminated, truncated, info = self.env.step(int(action))
        self.rewards.append(float(r))
        return self._read(info, info["outcome"] if terminated or truncated else None)

    def stop(self) -> None:
        self.stops += 1  # a simulated wire stops by itself between actions

    def close(self) -> None:
        self.env.close()

    def _read(self, info: dict, ended: str | None) -> Reading:
        return Reading(frame=self.env.render_frame(), torque=float(info["torque"]), tip=info["tip"], ended=ended)


def load_phantom(phantom: Phantom | str) -> Phantom:
    from casog.sim.phantom import Phantom

    if isinstance(phantom, Phantom):
        return phantom
    if phantom == "default":
        return Phantom.default()
    if str(phantom).endswith(".json"):
        return Phantom.load(phantom)
    raise ValueError(f"unknown phantom {phantom!r}: use 'default' or a phantom .json file")


def load_driver(spec: str, **kwargs: Any) -> RobotDriver:
    """``module:Class`` (or ``module:factory``) → a driver instance, called with ``kwargs``."""
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"--driver {spec!r}: expected module:Class, e.g. mylab.robot:Driver")
    factory = getattr(importlib.import_module(module), attr, None)
    if factory is None:
        raise ValueError(f"--driver {spec!r}: {module} has no {attr!r}")
    driver = factory(**kwargs)
    missing = [m for m in ("reset", "apply", "stop", "close") if not callable(getattr(driver, m, None))]
    if missing:
        raise TypeError(f"--driver {spec!r}: not a RobotDriver, lacks {', '.join(missing)}")
    return driver


# ---------------------------------------------------------------------------------------------- HTTP


class BridgeError(RuntimeError):
    """A delivery could not go on; the message is the server's error message when it sent one."""

    def __init__(self, message: str, status: int | None = None):
        super().__init__(message)
        self.status = status


def connect(url: str, token: str | None = None, timeout: float = 10.0) -> httpx.Client:
    """An HTTP client for the service at ``url`` (``http://host:8000``; a trailing ``/api/v1`` is fine)."""
    try:
        import httpx
    except ImportError:
        raise BridgeError("the bridge needs httpx: pip install 'casog[server]' (or just httpx)") from None

    base = url.rstrip("/").removesuffix(API_PREFIX)
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.Client(base_url=base, headers=headers, timeout=timeout)


def _error_text(r: httpx.Response) -> str:
    try:
        err = r.json()["error"]
        where = f" (field {err['field']})" if err.get("field") else ""
        return f"{err['message']}{where}"
    except Exception:  # noqa: BLE001 - not our JSON error body: show the start of whatever it is
        return r.text[:300] or r.reason_phrase


def _call(client: httpx.Client, method: str, path: str, what: str, **kwargs: Any) -> dict:
    import httpx

    try:
        r = client.request(method, API_PREFIX + path, **kwargs)
    except httpx.HTTPError as e:
        raise BridgeError(f"{what}: cannot reach the service ({type(e).__name__}: {e})") from None
    if r.status_code >= 400:
        raise BridgeError(f"{what}: HTTP {r.status_code}: {_error_text(r)}", r.status_code)
    return r.json()


def encode_png(frame: np.ndarray) -> bytes:
    import cv2

    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"a camera frame is (H, W, 3) uint8 RGB, got {frame.dtype} {frame.shape}")
    ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("the frame could not be PNG-encoded")
    return png.tobytes()


def post_step(client: httpx.Client, session_id: str, reading: Reading) -> dict:
    """One ``act`` call with the camera frame as PNG; returns the answer (action, safety, ...)."""
    if not (math.isfinite(reading.torque) and reading.torque >= 0):
        raise BridgeError(f"the robot reported an invalid torque {reading.torque!r}")
    params: dict[str, float] = {"torque": float(reading.torque)}
    if reading.tip is not None:
        params["tip_x"], params["tip_y"] = float(reading.tip[0]), float(reading.tip[1])
    return _call(client, "POST", f"/policy/sessions/{session_id}/act", "act", params=params,
                 content=encode_png(reading.frame), headers={"Content-Type": "image/png"})


# ---------------------------------------------------------------------------------------------- loop


@dataclass
class BridgeDelivery:
    """One finished delivery on the robot, as the bridge saw it (the simulator's counterpart in an
    evaluation is :class:`casog.evaluate.SimDelivery`)."""

    session_id: str
    outcome: str
    steps: int
    """Actions executed on the robot."""
    safety_stops: int
    """1 when the server raised its safety flag on any answer of this delivery (the last one included)."""
    episode_id: int | None
    """The autonomous episode the server stored (None without a phantom or with under two steps)."""
    model_ids: list[int] = field(default_factory=list)
    error: str | None = None

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def run_delivery(client: httpx.Client, driver: RobotDriver, phantom_id: str | None = "default",
                 max_steps: int = 200, robot: str | None = None, notes: str | None = None,
                 target: tuple[float, float] | None = None) -> BridgeDelivery:
    """One delivery through the policy endpoint; the robot is always stopped when this returns or raises.

    ``target``: where the delivery goes, an (x, y) point on the phantom (``None``: its own target); the
    session's answer names the centreline node used, and a model that sees targets is shown it.

    Raises :class:`BridgeError` (after stopping the robot and closing the session as ``aborted``)
    when the server answers with an error or cannot be reached; ``KeyboardInterrupt`` the same way.
    """
    if max_steps < 1:
        raise ValueError("max_steps must be at least 1")
    body = {"phantom_id": phantom_id, "robot": robot, "notes": notes}
    if target is not None:
        body["target"] = [float(target[0]), float(target[1])]
    opened = _call(client, "POST", "/policy/sessions", "open a delivery", json=body)
    sid = opened["id"]
    steps = 0
    safety = False
    model_ids: set[int] = set()
    try:
        reading = driver.reset()
        ending: str | None = None
        while True:
            answer = post_step(client, sid, reading)
            model_ids.add(int(answer["model_id"]))
            # A flag on the last answer counts too (the robot's own stop or the step limit may come
            # with it): the delivery had its safety stop even though that retract is not executed.
            safety = safety or bool(answer["safety"])
            if reading.ended is not None or ending is not None or steps >= max_steps:
                outcome = _robot_outcome(reading.ended) or ending or "truncated"
                break  # o_T is recorded; its answer is not executed
            reading = driver.apply(int(answer["action"]))
            steps += 1
            if answer["safety"]:  # the answer was the retract: executed once, then the delivery stops
                ending = "torque"
    except BaseException as e:
        _stop(driver)
        closed_err = _close_quietly(client, sid)
        if isinstance(e, BridgeError) and closed_err:
            raise BridgeError(f"{e}; closing the session failed too: {closed_err}", e.status) from None
        raise
    _stop(driver)
    closed = _call(client, "POST", f"/policy/sessions/{sid}/close", "close the delivery", json={"outcome": outcome})
    return BridgeDelivery(sid, outcome, steps, int(safety), closed.get("episode_id"), sorted(model_ids))


def _robot_outcome(ended: str | None) -> str | None:
    if ended is None:
        return None
    if ended not in ROBOT_OUTCOMES:
        raise BridgeError(f"the driver ended the delivery with {ended!r}; expected one of {ROBOT_OUTCOMES}")
    return ended


def _stop(driver: RobotDriver) -> None:
    driver.stop()  # if even this fails, that error is the one the operator must see


def _close_quietly(client: httpx.Client, sid: str) -> str | None:
    """Close an interrupted delivery as ``aborted``; returns the reason when that failed."""
    try:
        _call(client, "POST", f"/policy/sessions/{sid}/close", "close the delivery", json={"outcome": ABORTED})
    except BridgeError as e:
        return str(e)
    return None


@dataclass
class Summary:
    deliveries: list[BridgeDelivery]

    @property
    def successes(self) -> int:
        return sum(d.success for d in self.deliveries)

    @property
    def steps(self) -> int:
        return sum(d.steps for d in self.deliveries)

    @property
    def safety_stops(self) -> int:
        return sum(d.safety_stops for d in self.deliveries)

    def text(self) -> str:
        n = len(self.deliveries)
        outcomes: dict[str, int] = {}
        for d in self.deliveries:
            outcomes[d.outcome] = outcomes.get(d.outcome, 0) + 1
        by = ", ".join(f"{k} {v}" for k, v in sorted(outcomes.items()))
        episodes = [d.episode_id for d in self.deliveries if d.episode_id is not None]
        return (f"{n} deliveries: {self.successes} successful ({by}); {self.steps} steps "
                f"({self.steps / n if n else 0:.1f} per delivery); {self.safety_stops} safety stops; "
                f"episodes for review: {episodes}")


def drive_deliveries(client: httpx.Client, driver: RobotDriver, n: int, phantom_id: str | None = "default",
                   max_steps: int = 200, robot: str | None = None, progress: bool = True,
                   done: list[BridgeDelivery] | None = None, target: tuple[float, float] | None = None) -> Summary:
    """``n`` deliveries one after another, with a progress bar; stops at the first error (raised).

    Finished deliveries are appended to ``done`` as they end, so a caller still has them after an error.
    """
    from tqdm import tqdm

    done = [] if done is None else done
    with tqdm(total=n, desc="deliveries", unit="delivery", disable=not progress) as bar:
        for _ in range(n):
            d = run_delivery(client, driver, phantom_id, max_steps, robot, target=target)
            done.append(d)
            bar.set_postfix(last=f"{d.outcome}/{d.steps}", ok=sum(x.success for x in done))
            bar.update()
    return Summary(done)
