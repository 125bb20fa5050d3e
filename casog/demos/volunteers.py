"""Seven scripted volunteers standing in for the paper's seven gamepad operators.

A volunteer acts only on what a person at the gamepad sees — the camera view (here the observation's
two masks) and the vessel map they have studied (the phantom's centerline graph and target, which are
visible in the image) — plus their own memory of what they just did. They never read the hidden tip
roll. Like people, they resolve the mirror ambiguity by trying a rotation and watching whether the
projected bend moves the way they wanted, flipping their rotation direction when it did not.

Their habits follow the paper's table "Manipulation differences among volunteers": rotation-speed
preference, how readily they back up, how carefully they line up at a bifurcation, and how often
they slip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from casog.sim.actions import action_index
from casog.sim.phantom import Phantom
from casog.sim.physics import SimParams


@dataclass(frozen=True)
class Habits:
    """One volunteer's manipulation habits."""

    name: str
    fast_preference: float
    """Probability of holding R2 (fast rotation) when rotating."""
    approach_px: float
    """Distance before a bifurcation at which they start lining up the tip."""
    tolerance_deg: float
    """How closely the seen bend must match the wanted branch before they push on."""
    retreat_steps: int
    """Backward steps taken when backing out of trouble (a wrong branch, a stuck tip)."""
    line_up_backward: float
    """Probability of lining up while retracting (backward + rotation) instead of while advancing."""
    fidget: float
    """Probability of an unneeded rotation while advancing in a plain vessel segment."""
    push_persistence: int
    """Forward pushes on a stuck tip before they back off (3+ risks the torque limit)."""
    lapse: float
    """Probability of a careless action (a push without looking)."""
    notice_delay: int = 0
    """Steps they keep pushing before noticing the tip went into a wrong branch."""
    misjudge_deg: float = 15.0
    """Standard deviation of their reading of the tip's bend from the image."""


VOLUNTEERS: tuple[Habits, ...] = (
    Habits(
        "V1",
        fast_preference=0.35,
        approach_px=14,
        tolerance_deg=20,
        retreat_steps=4,
        line_up_backward=0.9,
        fidget=0.1,
        push_persistence=1,
        lapse=0.02,
        notice_delay=1,
    ),
    Habits(
        "V2",
        fast_preference=0.02,
        approach_px=18,
        tolerance_deg=24,
        retreat_steps=7,
        line_up_backward=0.9,
        fidget=0.15,
        push_persistence=1,
        lapse=0.02,
        notice_delay=1,
    ),
    Habits(
        "V3",
        fast_preference=0.06,
        approach_px=12,
        tolerance_deg=16,
        retreat_steps=6,
        line_up_backward=0.9,
        fidget=0.12,
        push_persistence=3,
        lapse=0.12,
        notice_delay=4,
        misjudge_deg=35.0,
    ),
    Habits(
        "V4",
        fast_preference=0.75,
        approach_px=14,
        tolerance_deg=20,
        retreat_steps=4,
        line_up_backward=0.9,
        fidget=0.05,
        push_persistence=1,
        lapse=0.02,
        notice_delay=1,
    ),
    Habits(
        "V5",
        fast_preference=0.97,
        approach_px=14,
        tolerance_deg=20,
        retreat_steps=4,
        line_up_backward=0.9,
        fidget=0.1,
        push_persistence=1,
        lapse=0.02,
        notice_delay=1,
    ),
    Habits(
        "V6",
        fast_preference=0.40,
        approach_px=10,
        tolerance_deg=12,
        retreat_steps=2,
        line_up_backward=0.3,
        fidget=0.03,
        push_persistence=2,
        lapse=0.1,
        notice_delay=4,
        misjudge_deg=30.0,
    ),
    Habits(
        "V7",
        fast_preference=0.0,
        approach_px=12,
        tolerance_deg=24,
        retreat_steps=2,
        line_up_backward=0.3,
        fidget=0.15,
        push_persistence=1,
        lapse=0.01,
        notice_delay=0,
    ),
)


class Eye:
    """What a person reads off the observation: where the tip is and which way its bend points."""

    def __init__(self, phantom: Phantom):
        self.phantom = phantom
        self.tree = phantom.tree
        h, w = phantom.shape
        # each node's pixel; the shaft is drawn exactly on them
        self.node_of_pixel = -np.ones(h * w, dtype=np.int64)
        order = np.argsort(self.tree.depth)[::-1]  # deepest node wins a shared pixel
        for v in order[::-1]:
            self.node_of_pixel[self.tree.pixel[v]] = v
        raster = np.ones((h, w), dtype=bool)
        raster.flat[self.tree.pixel] = False
        _, idx = ndimage.distance_transform_edt(raster, return_indices=True)
        self.nearest_node_pixel = (idx[0] * w + idx[1]).reshape(-1)  # nearest centerline pixel

    def tip(self, wire: np.ndarray) -> int:
        """The deepest node reached by following the wire from the inlet along the vessel centerline."""
        flat = wire.reshape(-1)
        t = self.tree
        best = stack_root = int(self.phantom.outset_node)
        stack = [stack_root]
        while stack:
            v = stack.pop()
            if t.depth[v] > t.depth[best]:
                best = v
            stack.extend(c for c in t.children[v] if flat[t.pixel[c]])
        return best

    def bend(self, wire: np.ndarray, tip: int) -> float | None:
        """Seen in-plane bend of the tip relative to the shaft (rad), None when too short to tell."""
        w = self.phantom.shape[1]
        flat = np.flatnonzero(wire.reshape(-1))
        shaft = set()
        node = tip
        while node >= 0:
            shaft.add(int(self.tree.pixel[node]))
            node = int(self.tree.parent[node])
        pts = np.array([(p % w, p // w) for p in flat if p not in shaft], dtype=np.float64)
        if not len(pts):
            return None
        tx, ty = self.phantom.nodes[tip]
        d = pts - (tx, ty)
        near = (d**2).sum(1) <= 36
        if not near.any():
            return None
        v = d[near].mean(0)
        if math.hypot(*v) < 0.7:
            return None
        h = self.tree.heading[tip]
        return _wrap(math.atan2(v[1], v[0]) - h)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


class VolunteerPolicy:
    """A scripted operator with given habits; call :meth:`act` with each observation."""

    def __init__(self, habits: Habits, phantom: Phantom, params: SimParams, rng: np.random.Generator):
        self.h = habits
        self.phantom = phantom
        self.tree = phantom.tree
        self.params = params
        self.rng = rng
        self.eye = Eye(phantom)
        self.reset()

    def reset(self) -> None:
        self.rot_dir = int(self.rng.choice([-1, 1]))  # which way they believe turns the bend toward the goal
        self.last_score: float | None = None
        self.last_tip: int | None = None
        self.last_forward = False
        self.stuck = 0
        self.retreat = 0
        self.off_path = 0

    def _rotation(self) -> int:
        return self.rot_dir * (2 if self.rng.random() < self.h.fast_preference else 1)

    def _next_bifurcation(self, tip: int) -> tuple[int, float] | None:
        t = self.tree
        for b in self.phantom.bifurcations_on_path():
            if t.depth[b] >= t.depth[tip] - 0.5:
                return b, float(t.depth[b] - t.depth[tip])
        return None

    def _branch_score(self, b: int, bend: float) -> float:
        """How much better the correct child matches the seen bend than the best wrong one (rad);
        positive means the tip would take the correct branch."""
        t = self.tree
        mismatch = np.abs(np.angle(np.exp(1j * (t.child_angle[b] - bend))))
        correct = np.array([bool(t.on_path[c]) for c in t.children[b]])
        return float(mismatch[~correct].min() - mismatch[correct].min())

    def act(self, obs: np.ndarray) -> int:
        wire = obs[1]
        tip = self.eye.tip(wire)
        moved = self.last_tip is None or tip != self.last_tip
        if self.last_forward and not moved:
            self.stuck += 1
        elif moved:
            self.stuck = 0
        self.last_tip = tip
        a = self._decide(tip, wire)
        self.last_forward = a < 5
        return a

    def _decide(self, tip: int, wire: np.ndarray) -> int:
        t, h, rng = self.tree, self.h, self.rng
        if rng.random() < h.lapse:
            return action_index(1, 0)
        if self.retreat > 0:
            self.retreat -= 1
            return action_index(-1, self._rotation() if rng.random() < 0.5 else 0)
        if not t.on_path[tip]:  # in a wrong branch: back out, once they notice
            self.off_path += 1
            if self.off_path <= h.notice_delay:
                return action_index(1, 0)
            self.retreat = h.retreat_steps - 1
            self.last_score = None
            return action_index(-1, 0)
        if self.stuck > h.push_persistence - 1 and self.stuck > 0:
            self.stuck = 0
            self.retreat = h.retreat_steps - 1
            self.rot_dir = -self.rot_dir
            return action_index(-1, self._rotation())
        self.off_path = 0
        nb = self._next_bifurcation(tip)
        if nb is None or nb[1] > h.approach_px:
            self.last_score = None
            rot = self._rotation() if rng.random() < h.fidget else 0
            return action_index(1, rot)
        b, dist = nb
        seen = self.eye.bend(wire, tip)
        seen = (0.0 if seen is None else seen) + rng.normal(0.0, math.radians(h.misjudge_deg))
        score = self._branch_score(b, seen)
        if score > math.radians(h.tolerance_deg):
            self.last_score = None
            return action_index(1, 0)
        if self.last_score is not None and score < self.last_score - math.radians(3):
            self.rot_dir = -self.rot_dir  # that rotation made it worse: the tip is the mirror image
        self.last_score = score
        back = dist < 5 or rng.random() < h.line_up_backward
        return action_index(-1 if back else 1, self._rotation())
