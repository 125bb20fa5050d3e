"""Transitions for offline RL, as in the paper's "Network structure" section.

Each transition is (o_{t-1}, a_{t-1}, o_t, a_t, r_t, o_{t+1}, done). At an episode's first step
o_{t-1} = o_t and a_{t-1} is the start action. The images stay bit-packed: ``frames`` holds every
observed guidewire mask once (packed rows), ``vessels`` one packed mask per phantom, and transitions
hold indices into them, so the whole dataset fits on the device at a few bytes per pixel row.
``targets`` holds one packed target disc (``casog.sim.observation.target_mask``) per (phantom, target)
pair the episodes go to, built here from each episode's ``meta.target`` (the phantom's own target when
absent), and ``goal`` indexes it: what ``observation="target"`` networks see as a fifth channel.
``done`` is true only for terminal states (success, torque limit, leaving the model): a truncated
episode's last transition still bootstraps.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from casog.data.episode import Episode
from casog.sim.actions import START_ACTION
from casog.sim.observation import target_mask
from casog.sim.phantom import Phantom


@dataclass
class Transitions:
    frames: np.ndarray  # (F, ceil(H*W/8)) uint8: packed guidewire masks of all episodes
    vessels: np.ndarray  # (P, ceil(H*W/8)) uint8: packed vessel mask per phantom
    image_shape: tuple[int, int]
    prev_frame: np.ndarray  # (N,) int64 index into frames: o_{t-1}
    frame: np.ndarray  # (N,) o_t
    next_frame: np.ndarray  # (N,) o_{t+1}
    phantom: np.ndarray  # (N,) int64 index into vessels
    prev_action: np.ndarray  # (N,) int64 a_{t-1} in [0, 10], 10 = start
    action: np.ndarray  # (N,) int64 a_t in [0, 10)
    reward: np.ndarray  # (N,) float32 r_t
    done: np.ndarray  # (N,) bool: o_{t+1} is terminal
    episode: np.ndarray  # (N,) int64 episode index
    step: np.ndarray  # (N,) int64 t within the episode (0-based)
    tip: np.ndarray  # (N, 2) float32 tip pixel (x, y) at o_t
    goal: np.ndarray | None = None  # (N,) int64 index into targets: where the transition's episode goes
    targets: np.ndarray | None = None  # (G, ceil(H*W/8)) uint8: packed target disc per (phantom, target)
    episode_success: np.ndarray | None = None  # (n_episodes,) bool outcome == "success", by episode index

    PER_TRANSITION = (
        "prev_frame",
        "frame",
        "next_frame",
        "phantom",
        "prev_action",
        "action",
        "reward",
        "done",
        "episode",
        "step",
        "tip",
        "goal",
    )

    def __len__(self) -> int:
        return int(self.action.shape[0])

    @property
    def n_episodes(self) -> int:
        return int(self.episode.max()) + 1 if len(self) else 0

    @classmethod
    def from_episodes(cls, episodes: list[Episode], phantoms: dict[str, Phantom]) -> Transitions:
        if not episodes:
            raise ValueError("no episodes")
        shape = episodes[0].image_shape
        pids = sorted({e.meta["phantom_id"] for e in episodes})
        vessels = np.stack([np.packbits(phantoms[p].vessel_mask.reshape(-1)) for p in pids])
        goals = [episode_phantom(e, phantoms) for e in episodes]
        keys = sorted({(ph.id, ph.target_node) for ph in goals})
        by_key = {(g.id, g.target_node): g for g in goals}
        targets = np.stack([np.packbits(target_mask(by_key[k].shape, by_key[k].target).reshape(-1)) for k in keys])
        cols: dict[str, list[np.ndarray]] = {k: [] for k in cls.PER_TRANSITION}
        frames, offset = [], 0
        for i, ep in enumerate(episodes):
            if ep.image_shape != shape:
                raise ValueError(f"episode {i}: image shape {ep.image_shape} differs from {shape}")
            t = ep.length
            steps = np.arange(t)
            frames.append(np.packbits(ep.wire.reshape(t + 1, -1), axis=1))
            cols["frame"].append(offset + steps)
            cols["prev_frame"].append(offset + np.maximum(steps - 1, 0))
            cols["next_frame"].append(offset + steps + 1)
            cols["phantom"].append(np.full(t, pids.index(ep.meta["phantom_id"])))
            cols["prev_action"].append(np.concatenate([[START_ACTION], ep.actions[:-1]]))
            cols["action"].append(ep.actions)
            cols["reward"].append(ep.rewards)
            done = np.zeros(t, dtype=bool)
            done[-1] = ep.terminated
            cols["done"].append(done)
            cols["episode"].append(np.full(t, i))
            cols["step"].append(steps)
            cols["tip"].append(ep.tip[:-1])
            cols["goal"].append(np.full(t, keys.index((goals[i].id, goals[i].target_node))))
            offset += t + 1
        arrays = {k: np.concatenate(v) for k, v in cols.items()}
        for k in ("prev_frame", "frame", "next_frame", "phantom", "prev_action", "action", "episode", "step",
                  "goal"):
            arrays[k] = arrays[k].astype(np.int64)
        arrays["reward"] = arrays["reward"].astype(np.float32)
        arrays["tip"] = arrays["tip"].astype(np.float32)
        success = np.array([e.success for e in episodes], dtype=bool)
        return cls(frames=np.concatenate(frames), vessels=vessels, image_shape=shape, episode_success=success,
                   targets=targets, **arrays)

    def select_episodes(self, keep: np.ndarray) -> Transitions:
        """The transitions of the episodes whose index is in ``keep`` (frames are shared, not copied)."""
        mask = np.isin(self.episode, keep)
        kw = {f.name: getattr(self, f.name) for f in fields(self)}
        for k in self.PER_TRANSITION:
            if kw[k] is not None:
                kw[k] = kw[k][mask]
        return Transitions(**kw)

    def split(self, valid_fraction: float = 0.2, seed: int = 0) -> tuple[Transitions, Transitions]:
        """Split the episodes present (never inside one) into train and validation, e.g. the paper's 4:1.

        Over the episode ids actually present, so a subset (BC's successful episodes) splits 4:1 too.
        """
        ids = np.random.default_rng(seed).permutation(np.unique(self.episode))
        if len(ids) < 2:
            raise ValueError("need at least 2 episodes to hold some out")
        n_valid = min(len(ids) - 1, max(1, round(valid_fraction * len(ids))))
        return self.select_episodes(ids[n_valid:]), self.select_episodes(ids[:n_valid])


def episode_phantom(episode: Episode, phantoms: dict[str, Phantom]) -> Phantom:
    """The phantom an episode was recorded in, sent to the episode's target: ``meta.target`` ((x, y) px, as
    the roadmap marks it) when present, else the phantom's own target (every episode written before
    targets existed). Raises ``KeyError`` for an unknown phantom, ``PhantomError`` for a target the phantom
    cannot take (:meth:`Phantom.with_target`)."""
    return meta_phantom(episode.meta, phantoms)


def meta_phantom(meta: dict, phantoms: dict[str, Phantom]) -> Phantom:
    """:func:`episode_phantom` from an episode's ``meta`` alone (``casog.data.episode.load_meta``)."""
    phantom = phantoms[meta["phantom_id"]]
    target = meta.get("target")
    return phantom if target is None else phantom.with_target(tuple(target))
