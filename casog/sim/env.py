"""``casog/GuidewireDelivery-v0``: the paper's guidewire-delivery POMDP as a gymnasium environment."""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from casog.sim.actions import N_ACTIONS
from casog.sim.observation import obs_channels, target_mask
from casog.sim.phantom import Phantom
from casog.sim.physics import (
    Events,
    SimParams,
    WireState,
    last_on_path_distance,
    reset_state,
    reward,
    tip_pixels,
    transition,
)


class GuidewireDeliveryEnv(gym.Env):
    """Deliver a guidewire through a planar vessel phantom to a target, seen by a top camera.

    ## Description
    A 2-DOF vascular robot translates and rotates a guidewire with an angled tip inside a 15×15 cm
    vessel phantom imaged at 140×140 px (Li et al., CASOG). The tip's roll is hidden: the image shows
    only its projected bend. See ``casog.sim.physics`` for the model and ``docs/simulator.md``.

    ## Action space
    ``Discrete(10)``: {forward, backward} × {none, slow CW, fast CW, slow CCW, fast CCW}, each held for
    0.5 s; the table is ``casog.sim.actions.ACTIONS`` (0 = forward, 5 = backward, ...).

    ## Observation space
    ``Box(0, 1, (2, H, W), uint8)``: channel 0 the vessel mask, channel 1 the guidewire mask
    (H = W = 140 for the default phantom). With ``observation="target"``, ``(3, H, W)``: channel 2 the
    target marked on the roadmap (``casog.sim.observation.target_mask``). ``render()``
    (``render_mode="rgb_array"``) gives a camera-like RGB frame that ``casog.sim.preprocess`` turns back
    into the two masks.

    ## Rewards
    As the paper's "Reward" paragraph: the decrease of the Dijkstra distance to the target while on
    the correct path; −20 entering a wrong branch, +20 coming back; −50 leaving the model through an
    open outlet; −100 when the motor torque exceeds the safe threshold. ``info["reward_terms"]``.

    ## Starting state
    Tip 10–15 px from the outset along the correct path; tip roll uniformly random.
    ``reset(options={"target": t})`` sends this delivery to another target of the same vessels (a node
    index or an (x, y) point, :meth:`Phantom.with_target`): the correct path, the reward and the success
    test follow it; without the option the delivery goes to the phantom's own target.
    ``reset(seed=s, options={"start_actions": a})`` starts instead at the state a delivery reaches after
    the actions ``a`` from ``reset(seed=s)`` — the whole hidden state (tip, rolls, backlash, pressure,
    carried travel) and the random stream as that delivery has them there, so that the same actions go
    on exactly as they would have; only the step count restarts at 0 (a new episode with its own
    200 steps). ``docs/simulator.md``, "Starting at a stored state".

    ## Episode end
    Terminated on success (tip on the correct path within 5 px of the target), on the torque limit,
    and on leaving the model (``SimParams.exit_terminates``). Truncated after 200 steps.

    ## Arguments
    ``phantom`` (default ``Phantom.default()``), ``params`` (:class:`SimParams`), ``render_mode``,
    ``observation`` (``"paper"`` or ``"target"``), and any :class:`SimParams` field as a keyword (e.g.
    ``branch_noise_deg=0``).

    ## Version history
    v0: first version; the ``observation`` argument and the ``target`` reset option were added within
    it (the default observation is unchanged). ``info["events"]`` is the :class:`Events` object.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        phantom: Phantom | None = None,
        params: SimParams | None = None,
        render_mode: str | None = None,
        observation: str = "paper",
        **param_overrides: Any,
    ):
        self.base_phantom = phantom if phantom is not None else Phantom.default()
        self.params = replace(params or SimParams(), **param_overrides)
        self.render_mode = render_mode
        self.observation = observation
        self.n_channels = obs_channels(observation)
        h, w = self.base_phantom.shape
        self.observation_space = spaces.Box(0, 1, (self.n_channels, h, w), np.uint8)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self._shaft = np.zeros(h * w, dtype=np.int32)  # how many shaft nodes cover each pixel
        # the observation without the tip: [vessel, shaft > 0 (kept up to date with _shaft), target]
        self._frame = np.zeros((self.n_channels, h * w), dtype=np.uint8)
        self._frame[0] = self.base_phantom.vessel_mask.reshape(-1)
        self._wire = self._frame[1]
        self._tip_px: list[int] = []
        self._targets: dict[int, tuple[Phantom, np.ndarray]] = {}  # target node -> (phantom, its channel)
        self._use_target(self.base_phantom.target_node)
        self.state: WireState | None = None
        self._outcome = ""

    # ------------------------------------------------------------------ gymnasium API
    def _use_target(self, target) -> None:
        """Make ``target`` (a node or an (x, y) point) the current delivery's: phantom, tree and channel."""
        node = self.base_phantom.with_target(target).target_node
        if node not in self._targets:
            ph = self.base_phantom.with_target(node)
            self._targets[node] = (ph, target_mask(ph.shape, ph.target).astype(np.uint8).reshape(-1))
        self.phantom, channel = self._targets[node]
        if self.n_channels == 3:
            self._frame[2] = channel
        self.tree = self.phantom.tree
        self.target = self.phantom.target  # (x, y) of the current delivery's target

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self._use_target(options.get("target", self.base_phantom.target_node))
        self.state = reset_state(self.phantom, self.params, self.np_random)
        still = self._still()
        if "start_actions" in options:
            if "tip_node" in options or "tip_roll" in options:
                raise ValueError("give start_actions or tip_node/tip_roll, not both")
            still = self._advance(options["start_actions"])
        if "tip_node" in options or "tip_roll" in options:  # constructed situations (tests, figures)
            self.place(
                int(options.get("tip_node", self.state.tip)),
                float(options.get("tip_roll", self.state.tip_roll)),
            )
        self._redraw()
        self._outcome = ""
        return self._obs(), self._info(still, {})

    def _advance(self, actions) -> Events:
        """Apply ``actions`` silently (the same :func:`transition`, the same random stream) and restart the
        step count; returns the resting events of the state reached (its torque and distance).

        Raises ``ValueError`` when an action is not in the action space or the delivery ends before the
        last one: a start state is one that a delivery goes on from."""
        actions = [int(a) for a in actions]
        ev = None
        for k, a in enumerate(actions):
            if not 0 <= a < N_ACTIONS:
                raise ValueError(f"start_actions[{k}] = {a} is not an action (0 to {N_ACTIONS - 1})")
            self.state, ev = transition(self.phantom, self.params, self.state, a, self.np_random)
            ended = self._ending(ev)
            if ended:
                raise ValueError(f"start_actions[{k}] ends the delivery ({ended}): a start state must be one "
                                 "that a delivery goes on from")
        self.state.steps = 0
        if ev is None:
            return self._still()
        return Events.still(ev.torque, ev.distance)

    def place(self, tip_node: int, tip_roll: float, motor_roll: float | None = None) -> np.ndarray:
        """Put the tip at ``tip_node`` (the shaft on the tree path to it) with the given roll; returns
        the observation. For constructed situations: tests, figures, demonstrations."""
        s = self.state
        s.tip, s.tip_roll = int(tip_node), float(tip_roll)
        s.motor_roll = float(tip_roll if motor_roll is None else motor_roll)
        s.pressure, s.carry = 0.0, 0.0
        s.last_on_path_distance = last_on_path_distance(self.phantom, s.tip)
        self._redraw()
        return self._obs()

    def _redraw(self) -> None:
        self._shaft[:] = 0
        node = self.state.tip
        while node >= 0:
            self._shaft[self.tree.pixel[node]] += 1
            node = int(self.tree.parent[node])
        np.greater(self._shaft, 0, out=self._wire, casting="unsafe")
        self._tip_px = tip_pixels(self.phantom, self.params, self.state)

    def _still(self) -> Events:
        return Events.still(0.0, self.state.last_on_path_distance)

    def step(self, action):
        assert self.state is not None, "call reset() first"
        old = self.state.tip
        self.state, ev = transition(self.phantom, self.params, self.state, int(action), self.np_random)
        self._move_shaft(old, self.state.tip)
        self._tip_px = tip_pixels(self.phantom, self.params, self.state)
        terms = reward(self.params, ev)
        r = float(sum(terms.values()))
        ended = self._ending(ev)
        truncated = ended == "truncated"
        terminated = bool(ended) and not truncated
        if ended:
            self._outcome = ended
        return self._obs(), r, terminated, truncated, self._info(ev, terms)

    def _ending(self, ev: Events) -> str:
        """How the delivery ends after the action that gave ``ev``: ``success``, ``torque`` or ``exit``
        (terminated), ``truncated`` (the step limit), or ``""`` (it goes on)."""
        if ev.success:
            return "success"
        if ev.over_torque:
            return "torque"
        if ev.exited and self.params.exit_terminates:
            return "exit"
        return "truncated" if self.state.steps >= self.params.max_steps else ""

    def render(self):
        if self.render_mode == "rgb_array":
            return self.render_frame()
        return None

    # ------------------------------------------------------------------ helpers
    def render_frame(self, scale: int = 1) -> np.ndarray:
        """A camera-like RGB frame (H·scale, W·scale, 3) uint8 of the current state."""
        from casog.sim.render import camera_frame

        return camera_frame(self.phantom.vessel_mask, self.wire_mask(), self.np_random, scale=scale)

    def wire_mask(self) -> np.ndarray:
        m = self._wire.astype(bool)
        m[self._tip_px] = True
        return m.reshape(self.phantom.shape)

    def _obs(self) -> np.ndarray:
        obs = self._frame.copy()
        wire = obs[1]
        for px in self._tip_px:  # a few pixels: a loop is faster than fancy indexing with a list
            wire[px] = 1
        return obs.reshape(self.n_channels, *self.phantom.shape)

    def _move_shaft(self, old: int, new: int) -> None:
        """Follow the leader: add the nodes the tip advanced over, remove those it retracted from."""
        depth, parent, pixel = self.tree.depth, self.tree.parent, self.tree.pixel
        if depth[new] > depth[old]:
            node, sign, stop = new, 1, old
        else:
            node, sign, stop = old, -1, new
        shaft, wire = self._shaft, self._wire
        while node != stop and node >= 0:
            px = pixel[node]
            shaft[px] += sign
            wire[px] = shaft[px] > 0
            node = parent[node]

    def _info(self, ev: Events, terms: dict[str, float]) -> dict[str, Any]:
        # On every step's path: plain floats and the frozen Events object itself, no copies
        s = self.state
        tip = s.tip
        x, y = self.phantom.nodes[tip].tolist()
        return {
            "tip": (x, y),
            "tip_node": tip,
            "roll": math.remainder(s.tip_roll, 2 * math.pi),
            "motor_roll": float(s.motor_roll),
            "torque": float(ev.torque),
            "on_path": bool(self.tree.on_path[tip]),
            "distance": float(ev.distance),
            "inserted_px": float(self.tree.depth[tip]),
            "success": bool(ev.success),
            "outcome": self._outcome,
            "step": s.steps,
            "reward_terms": terms,
            "events": ev,
            "target": self.target,
        }
