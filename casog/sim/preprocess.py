"""Camera frame -> the two binary masks of the observation, with OpenCV.

The paper preprocesses the top-camera image "into binary images of the vessel and the guidewire".
Here: resize to the network's 140×140, flatten the lighting by dividing by a heavily blurred copy of
the brightest channel, then threshold — the guidewire is dark in every channel, the vessel is red
(high red-minus-green); the vessel mask includes the pixels the wire covers (the wire lies inside a
vessel). Small specks are removed by connected-component filtering.
"""

from __future__ import annotations

import cv2
import numpy as np

WIRE_MAX_BRIGHTNESS = 0.53  # of the local background level
VESSEL_MIN_REDNESS = 0.28  # (R - G) / local background level
MIN_COMPONENT_PX = 6


def _drop_specks(mask: np.ndarray, min_px: int) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_px
    return keep[lab]


def preprocess(frame: np.ndarray, size: tuple[int, int] = (140, 140)) -> tuple[np.ndarray, np.ndarray]:
    """RGB uint8 frame (H, W, 3) -> (vessel, wire) bool masks of ``size`` (H, W)."""
    if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB frame, got {frame.dtype} {frame.shape}")
    img = frame
    if img.shape[:2] != size:
        img = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_AREA)
    f = img.astype(np.float32)
    bright = f.max(axis=2)
    background = cv2.dilate(bright, np.ones((15, 15), np.uint8))  # local white level
    background = cv2.GaussianBlur(background, (0, 0), 8) + 1.0
    value = bright / background
    redness = (f[..., 0] - f[..., 1]) / background
    wire = value < WIRE_MAX_BRIGHTNESS
    vessel = (redness > VESSEL_MIN_REDNESS) | wire
    return _drop_specks(vessel, MIN_COMPONENT_PX), _drop_specks(wire, 2)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0
