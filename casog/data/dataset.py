"""A dataset folder: ``phantoms/<phantom_id>.json`` (+ ``.png`` vessel mask) and ``*.npz`` episodes.

Each phantom is stored once; every episode names its phantom in ``meta.phantom_id``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from casog.data.episode import Episode, EpisodeFormatError, load_episode, save_episode
from casog.sim.phantom import Phantom


@dataclass
class Dataset:
    episodes: list[Episode]
    phantoms: dict[str, Phantom]
    paths: list[Path]

    def __len__(self) -> int:
        return len(self.episodes)

    @property
    def n_steps(self) -> int:
        return sum(e.length for e in self.episodes)


def save_phantom(phantom: Phantom, root: str | os.PathLike) -> Path:
    return phantom.save(Path(root) / "phantoms")


def load_dataset(root: str | os.PathLike) -> Dataset:
    """Load every ``*.npz`` under ``root`` (sorted by name) and the phantoms they name."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset folder")
    phantoms: dict[str, Phantom] = {}
    for p in sorted((root / "phantoms").glob("*.json")):
        ph = Phantom.load(p)
        phantoms[ph.id] = ph
    paths = sorted(root.glob("*.npz"))
    if not paths:
        raise FileNotFoundError(f"{root}: no episode files (*.npz)")
    episodes = []
    for p in paths:
        ep = load_episode(p)
        pid = ep.meta["phantom_id"]
        if pid not in phantoms:
            raise EpisodeFormatError(
                p, "meta.phantom_id", f"phantom {pid!r} not found in {root / 'phantoms'}"
            )
        if ep.image_shape != phantoms[pid].shape:
            raise EpisodeFormatError(
                p, "image_shape", f"{ep.image_shape} differs from phantom {pid!r} {phantoms[pid].shape}"
            )
        episodes.append(ep)
    return Dataset(episodes, phantoms, paths)


def write_dataset(root: str | os.PathLike, episodes: list[Episode], phantoms: list[Phantom]) -> list[Path]:
    root = Path(root)
    for ph in phantoms:
        save_phantom(ph, root)
    out = []
    for i, ep in enumerate(episodes):
        name = ep.meta.get("name") or f"ep{i:04d}"
        out.append(save_episode(ep, root / f"{name}.npz"))
    return out
