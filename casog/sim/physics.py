"""Guidewire physics and the paper's reward, as pure functions over a small state.

One implementation of each rule: the gymnasium env (``env.py``) is a thin wrapper around
:func:`reset_state`, :func:`transition` and :func:`reward`, and everything else (synthetic
volunteers, evaluation, tests) goes through the env. :func:`track_rewards` applies the same reward
rule to a delivery seen only as a tip track (the service's policy endpoint).

Model (``docs/simulator.md`` says why each choice was made):

- **Follow the leader.** The tip sits on a node of the centerline tree; the shaft is the tree path
  from the outset to the tip, so it lies exactly where the tip has been. Retracting walks back along it.
- **Angled tip, hidden roll.** The tip is bent by ``bend`` from the shaft, towards the roll angle
  φ around the shaft. The camera sees the projection: an in-plane deflection
  ψ = atan2(sin(bend)·cos φ, cos(bend)). φ and −φ project identically (a roll and its mirror image),
  yet the same rotation moves them in opposite directions — the paper's partial observability.
- **Roll transmission.** The motor roll reaches the tip through backlash: the tip turns only once the
  motor has taken up a dead band that grows with inserted length and with the path's total curvature.
- **Rotation acts only while translating**: an action's rotation is applied in proportion to the
  translation actually realised, one node at a time.
- **Bifurcations.** Passing a branching node, the tip enters the child whose direction best matches
  its projected direction ψ (plus Gaussian noise). When the two best children match almost equally
  the tip meets the carina and the advance is blocked for that step.
- **Torque.** The motor-torque proxy is friction (grows with inserted length and curvature) plus a
  pressure term that builds when a commanded advance is not realised (dead end, carina, wall) and
  relaxes when the wire moves; over ``torque_limit`` the delivery stops with −100.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from casog.sim.actions import ACTIONS
from casog.sim.centerline import Tree
from casog.sim.phantom import Phantom


@dataclass(frozen=True)
class SimParams:
    """Simulator parameters. Defaults: a skilled operator needs about 50–60 steps on the default phantom."""

    translation_px: float = 3.5
    """Advance or retraction per 0.5 s action (px). The tip moves node by node (nodes are about 1 px
    apart); the fractional remainder carries over to the next action."""
    slow_rotation_deg: float = 25.0
    """Motor roll per slow-rotation action."""
    fast_rotation_deg: float = 75.0
    """Motor roll per fast-rotation action."""
    bend_deg: float = 50.0
    """Angle of the tip bend relative to the shaft; bounds the visible deflection."""
    tip_length_px: float = 4.0
    """Length of the bent tip segment drawn in the guidewire mask."""
    branch_noise_deg: float = 8.0
    """Standard deviation of the noise on the tip direction when choosing a branch."""
    carina_margin_deg: float = 10.0
    """When the best two branches match within this margin, the tip meets the carina (blocked)."""
    backlash_deg: float = 4.0
    """Dead band of the roll transmission at zero inserted length."""
    backlash_per_100px_deg: float = 8.0
    """Extra dead band per 100 px inserted."""
    backlash_per_rad_deg: float = 3.0
    """Extra dead band per radian of accumulated path curvature."""
    friction_per_100px: float = 0.10
    """Torque from friction per 100 px of inserted wire."""
    friction_per_rad: float = 0.03
    """Torque from friction per radian of accumulated path curvature."""
    block_pressure: float = 0.5
    """Pressure added per fully blocked advance."""
    pressure_decay: float = 0.6
    """Pressure kept from one step to the next while pushing."""
    pressure_release: float = 0.2
    """Pressure kept after a step that moved the wire (forward or back)."""
    torque_limit: float = 1.0
    """Safe motor-torque threshold: above it the delivery stops with −100."""
    min_inserted_px: float = 2.0
    """The wire cannot be retracted out of the outset beyond this."""
    start_min_px: float = 10.0
    start_max_px: float = 15.0
    """Initial tip distance from the outset along the path (paper: 10–15 px)."""
    success_radius_px: float = 5.0
    """Success: tip on the correct path within this Euclidean distance of the target."""
    max_steps: int = 200
    """Truncation (paper: the maximum time step is 200)."""
    exit_terminates: bool = True
    """Leaving the model through an open outlet ends the episode (with −50); False keeps the tip at the outlet."""
    wrong_branch_penalty: float = 20.0
    exit_penalty: float = 50.0
    torque_penalty: float = 100.0


@dataclass
class WireState:
    tip: int  # node index of the distal tip
    tip_roll: float  # φ, the hidden roll of the angled tip (rad)
    motor_roll: float  # roll commanded at the proximal end (rad)
    pressure: float  # blocked-advance pressure (torque units)
    last_on_path_distance: float  # distance to target when last on the correct path (for the reward)
    steps: int = 0
    carry: float = 0.0  # fractional node travel carried to the next action


@dataclass(frozen=True)
class Events:
    """What one action did; :func:`reward` turns it into the paper's reward terms."""

    moved: int  # nodes actually travelled (forward or back)
    blocked: bool  # a commanded advance was not (fully) realised
    left_path: bool  # tip went from the correct path into a wrong branch
    returned: bool  # tip came back from a wrong branch to the correct path
    exited: bool  # wire left the model through an open outlet
    torque: float
    over_torque: bool
    success: bool
    distance: float  # Dijkstra distance of the tip pixel to the target
    progress: float  # decrease of distance while on the correct path

    @classmethod
    def still(cls, torque: float, distance: float) -> Events:
        """Nothing happened (a reset, a start state): no motion, no event, the tip's torque and distance."""
        return cls(moved=0, blocked=False, left_path=False, returned=False, exited=False, torque=torque,
                   over_torque=False, success=False, distance=distance, progress=0.0)


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def deflection(params: SimParams, roll: float) -> float:
    """Projected in-plane deflection ψ of the bent tip for roll φ: atan2(sin β cos φ, cos β)."""
    b = math.radians(params.bend_deg)
    return math.atan2(math.sin(b) * math.cos(roll), math.cos(b))


def backlash(params: SimParams, tree: Tree, node: int) -> float:
    """Dead band (rad) of the roll transmission with the tip at ``node``."""
    t = tree.py
    return math.radians(
        params.backlash_deg
        + params.backlash_per_100px_deg * t.depth[node] / 100.0
        + params.backlash_per_rad_deg * t.cum_turn[node]
    )


def friction(params: SimParams, tree: Tree, node: int) -> float:
    t = tree.py
    return params.friction_per_100px * t.depth[node] / 100.0 + params.friction_per_rad * t.cum_turn[node]


def tip_distance(phantom: Phantom, node: int) -> float:
    """Dijkstra distance (px over vessel pixels) from the tip's pixel to the target."""
    return phantom.node_distance[node]


def last_on_path_distance(phantom: Phantom, node: int) -> float:
    """The distance the progress term telescopes from with the tip at ``node``: the tip's own distance
    when ``node`` is on the correct path; off it, that of the node where the tip left the path (its
    nearest on-path ancestor)."""
    tree = phantom.tree
    while not tree.on_path[node] and tree.parent[node] >= 0:
        node = int(tree.parent[node])
    return tip_distance(phantom, node)


def telescoped_progress(last: float, distance: float, on_path: bool) -> tuple[float, float]:
    """(progress, the new last on-path distance) with the tip ``distance`` from the target and ``last`` the
    last on-path distance: on the correct path the decrease ``last − distance``, and ``distance`` becomes
    the last; off it 0, ``last`` kept."""
    if on_path:
        return last - distance, distance
    return 0.0, last


def reset_state(phantom: Phantom, params: SimParams, rng: np.random.Generator) -> WireState:
    """Tip 10–15 px from the outset along the correct path, roll uniformly random."""
    tree = phantom.tree
    start = rng.uniform(params.start_min_px, params.start_max_px)
    path = tree.correct_path
    node = int(path[min(int(np.searchsorted(tree.depth[path], start)), len(path) - 1)])
    roll = float(rng.uniform(-math.pi, math.pi))
    return WireState(node, roll, roll, 0.0, tip_distance(phantom, node))


def _rotate(params: SimParams, tree: Tree, s: WireState, dmotor: float) -> None:
    """Turn the motor by ``dmotor``; the tip follows once the backlash dead band is taken up."""
    s.motor_roll += dmotor
    band = backlash(params, tree, s.tip)
    lag = s.motor_roll - s.tip_roll
    if lag > band:
        s.tip_roll += lag - band
    elif lag < -band:
        s.tip_roll += lag + band


def choose_child(
    params: SimParams, tree: Tree, node: int, roll: float, rng: np.random.Generator
) -> int | None:
    """The child a tip with roll φ enters at ``node``; None when it meets the carina (blocked)."""
    kids = tree.children[node]
    if len(kids) == 1:
        return kids[0]
    psi = deflection(params, roll) + rng.normal(0.0, math.radians(params.branch_noise_deg))
    mismatch = np.abs(np.angle(np.exp(1j * (tree.child_angle[node] - psi))))
    order = np.argsort(mismatch)
    if mismatch[order[1]] - mismatch[order[0]] < math.radians(params.carina_margin_deg):
        return None
    return kids[int(order[0])]


def transition(
    phantom: Phantom, params: SimParams, state: WireState, action: int, rng: np.random.Generator
) -> tuple[WireState, Events]:
    """Apply one 0.5 s action; returns the new state and what happened."""
    tree = phantom.tree
    a = ACTIONS[action]
    s = WireState(state.tip, state.tip_roll, state.motor_roll, state.pressure, state.last_on_path_distance,
                  state.steps + 1, state.carry)
    t = tree.py
    was_on_path = t.on_path[s.tip]
    sign = (a.rotation > 0) - (a.rotation < 0)
    rot_total = math.radians(params.fast_rotation_deg if a.fast else params.slow_rotation_deg) * sign
    travel = s.carry + params.translation_px
    n = int(travel)
    s.carry = travel - n
    moved, blocked, exited = 0, False, False
    for _ in range(n):
        if a.translation > 0:
            kids = tree.children[s.tip]
            if not kids:
                if t.outlet[s.tip]:
                    exited = True
                else:
                    blocked = True  # dead end
                break
            nxt = choose_child(params, tree, s.tip, s.tip_roll, rng)
            if nxt is None:
                blocked = True  # carina
                break
        else:
            if t.depth[s.tip] <= params.min_inserted_px or t.parent[s.tip] < 0:
                break
            nxt = t.parent[s.tip]
        s.tip = nxt
        moved += 1
        _rotate(params, tree, s, rot_total / n)  # rotation takes effect only while translating
    if a.translation > 0 and blocked:
        s.pressure = s.pressure * params.pressure_decay + params.block_pressure * (1 - moved / n)
    elif moved:
        s.pressure *= params.pressure_release
    torque = friction(params, tree, s.tip) + s.pressure
    on_path = t.on_path[s.tip]
    dist = tip_distance(phantom, s.tip)
    progress, s.last_on_path_distance = telescoped_progress(s.last_on_path_distance, dist, on_path)
    tx, ty = phantom.nodes[s.tip]
    gx, gy = phantom.nodes[phantom.target_node]
    success = on_path and math.hypot(tx - gx, ty - gy) <= params.success_radius_px
    return s, Events(moved=moved, blocked=blocked, left_path=was_on_path and not on_path,
                     returned=(not was_on_path) and on_path, exited=exited, torque=torque,
                     over_torque=torque > params.torque_limit, success=success, distance=dist, progress=progress)


def reward(params: SimParams, ev: Events) -> dict[str, float]:
    """The paper's reward terms; r_t is their sum.

    progress: decrease of the distance to the target while on the correct path (telescoping: after a
    detour it is measured from the last on-path distance); branch: −20 entering a wrong branch, +20
    coming back; exit: −50 leaving the model; torque: −100 over the safe threshold.
    """
    return {
        "progress": ev.progress,
        "branch": params.wrong_branch_penalty * (float(ev.returned) - float(ev.left_path)),
        "exit": -params.exit_penalty * float(ev.exited),
        "torque": -params.torque_penalty * float(ev.over_torque),
    }


def track_rewards(phantom: Phantom, tip: np.ndarray, torque: np.ndarray, outcome: str,
                  params: SimParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """r_0..r_{T-2} and on_path_0..on_path_{T-1} of a delivery from its tip track (T, 2) and torque (T,).

    The reward rule (:func:`reward`) applied to the events the track shows, for deliveries seen only
    from outside (a robot's, through the policy endpoint): each tip is put on the nearest centerline
    node; the progress telescopes from the last on-path distance, as in :func:`transition`; −20/+20
    for leaving/rejoining the correct path; −50 on the last transition of an ``exit`` delivery; −100
    where the torque after an action is over ``params.torque_limit``. For the simulator (whose
    reported tip is its tip node's position) this gives the env's rewards exactly
    (``tests/test_rewards.py``, ``tests/test_bridge.py``).
    """
    params = params or SimParams()
    tree = phantom.tree
    d2 = ((tip[:, None, :].astype(np.float64) - phantom.nodes[None, :, :]) ** 2).sum(axis=2)  # (T, N)
    nodes = d2.argmin(axis=1)
    on_path = tree.on_path[nodes].astype(bool)
    last = last_on_path_distance(phantom, int(nodes[0]))
    rewards = np.zeros(len(nodes) - 1, dtype=np.float32)
    for t in range(len(nodes) - 1):
        dist = tip_distance(phantom, int(nodes[t + 1]))
        progress, last = telescoped_progress(last, dist, bool(on_path[t + 1]))
        ev = Events(moved=0, blocked=False, left_path=bool(on_path[t] and not on_path[t + 1]),
                    returned=bool(on_path[t + 1] and not on_path[t]),
                    exited=outcome == "exit" and t == len(nodes) - 2, torque=float(torque[t + 1]),
                    over_torque=bool(torque[t + 1] > params.torque_limit), success=False, distance=dist,
                    progress=progress)
        rewards[t] = sum(reward(params, ev).values())
    return rewards, on_path


def tip_pixels(phantom: Phantom, params: SimParams, state: WireState) -> list[int]:
    """Flat pixel indices of the bent tip segment as the camera sees it (projected)."""
    tree = phantom.tree
    h, w = phantom.shape
    b = math.radians(params.bend_deg)
    psi = deflection(params, state.tip_roll)
    proj = math.hypot(math.cos(b), math.sin(b) * math.cos(state.tip_roll))  # foreshortening
    ang = tree.heading[state.tip] + psi
    x0, y0 = phantom.nodes[state.tip]  # float32: x0 + k·cos is float32 arithmetic (NEP 50)
    c, s = math.cos(ang), math.sin(ang)
    vessel = phantom.vessel_mask
    out = []
    for k in range(1, int(round(params.tip_length_px * proj)) + 1):
        # round(float(v)) is round(v) for a float32 v (both half to even), without numpy's slow __round__
        x, y = round(float(x0 + k * c)), round(float(y0 + k * s))
        if 0 <= x < w and 0 <= y < h and vessel[y, x]:
            out.append(y * w + x)
    return out
