"""What the policy sees: the paper's two masks, or those and the target marked on the roadmap.

``observation="paper"`` (the default, what reproduces the paper's table): channel 0 the vessel mask,
channel 1 the guidewire mask. ``observation="target"`` adds channel 2, the target as a clinician marks
it on the roadmap: a filled disc of :data:`TARGET_RADIUS_PX` at the target point. The target comes from
the phantom registry and the episode's metadata, never from the camera, so the channel is built where an
episode is loaded or a session opened (:func:`target_mask`), never stored per step. This module is the
one place that draws it: the environment, the training data, the policy and the service all call it.
"""

from __future__ import annotations

import numpy as np

OBSERVATIONS = ("paper", "target")
TARGET_RADIUS_PX = 3.0
"""Radius of the target disc in the full-size (140×140) image: 7 px across, about 7.5 mm, so that it
survives the network's 2× max-pool as a 3–4 px disc."""


def check_observation(observation: str) -> str:
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {OBSERVATIONS}, not {observation!r}")
    return observation


def obs_channels(observation: str) -> int:
    """Channels of one observation: 2 (vessel, wire) or 3 (vessel, wire, target)."""
    return 2 + (check_observation(observation) == "target")


def target_mask(shape: tuple[int, int], target: tuple[float, float],
                radius: float = TARGET_RADIUS_PX) -> np.ndarray:
    """(H, W) bool: the disc of ``radius`` px around the (x, y) ``target``, clipped to the image."""
    h, w = shape
    x, y = float(target[0]), float(target[1])
    yy, xx = np.ogrid[:h, :w]
    return (xx - x) ** 2 + (yy - y) ** 2 <= radius**2
