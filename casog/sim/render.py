"""A camera-like RGB frame of the phantom: what a top camera over the 3D-printed model would see.

Vessel and wire colours, a lighting gradient, Gaussian blur and sensor noise. ``casog.sim.preprocess``
turns such a frame back into the binary masks the networks take.
"""

from __future__ import annotations

import cv2
import numpy as np

BACKGROUND = np.array([228, 232, 236], dtype=np.float32)  # RGB, the white phantom base
VESSEL = np.array([196, 58, 52], dtype=np.float32)  # dyed fluid in the vessels
WIRE = np.array([34, 36, 44], dtype=np.float32)  # the dark guidewire
NOISE_SIGMA = 6.0  # sensor noise (grey levels)
BLUR_SIGMA = 0.6  # optics (px at 140 px scale)


def camera_frame(
    vessel: np.ndarray, wire: np.ndarray, rng: np.random.Generator | None = None, scale: int = 1
) -> np.ndarray:
    """(H·scale, W·scale, 3) uint8 RGB frame from the two (H, W) masks."""
    rng = rng if rng is not None else np.random.default_rng(0)
    if scale != 1:
        vessel = (
            cv2.resize(vessel.astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) > 0
        )
        wire = (
            cv2.resize(wire.astype(np.uint8), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) > 0
        )
    h, w = vessel.shape
    img = np.empty((h, w, 3), dtype=np.float32)
    img[:] = BACKGROUND
    img[vessel] = VESSEL
    img[wire] = WIRE
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    light = 0.88 + 0.18 * (xx / w) * 0.6 + 0.18 * (1 - yy / h) * 0.4  # lamp above the top-right corner
    img *= light[..., None]
    img = cv2.GaussianBlur(img, (0, 0), BLUR_SIGMA * scale)
    img += rng.normal(0.0, NOISE_SIGMA, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8)
