"""What a robot bridge sends, checked and decoded: a camera frame (PNG/JPEG, bounded from its header
before it is decoded) or bit-packed masks, and the readings beside it (torque, tip) — into an
:class:`Observation`. Masks are stored bit-packed (:func:`pack_mask`, :func:`unpack_mask`)."""

from __future__ import annotations

import base64
import binascii
import math
from dataclasses import dataclass

import cv2
import numpy as np

from backend.errors import InvalidInput, TooLarge
from backend.schemas.policy import PackedObservation
from casog.sim.preprocess import preprocess


@dataclass
class Observation:
    vessel: np.ndarray  # (H, W) bool
    wire: np.ndarray  # (H, W) bool
    torque: float
    tip: tuple[float, float] | None = None

    def stacked(self) -> np.ndarray:
        return np.stack([self.vessel, self.wire]).astype(np.uint8)  # (2, H, W), as the env's obs


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers (baseline, progressive, lossless, arithmetic...): every 0xC0-0xCF but
# DHT (C4), JPG (C8) and DAC (CC), which are tables, not frame headers.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def image_size(body: bytes) -> tuple[str, int, int]:
    """(format, width, height) of a PNG or JPEG from its header, without decoding it.

    The format is taken from the first bytes, not from the content type: ``cv2.imdecode`` decodes
    whatever it recognises (BMP, TIFF, HDR...), so only these two are let through to it."""
    if body.startswith(PNG_SIGNATURE):
        if len(body) < 24 or body[12:16] != b"IHDR":
            raise InvalidInput("a PNG without its IHDR header", field="body")
        return "png", int.from_bytes(body[16:20], "big"), int.from_bytes(body[20:24], "big")
    if body.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(body):
            if body[i] != 0xFF:
                break
            marker = body[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
                i += 2
                continue
            if marker == 0xDA:  # start of scan before any frame header
                break
            if marker in _JPEG_SOF:
                if i + 9 > len(body):
                    break
                return "jpeg", int.from_bytes(body[i + 7:i + 9], "big"), int.from_bytes(body[i + 5:i + 7], "big")
            i += 2 + int.from_bytes(body[i + 2:i + 4], "big")
        raise InvalidInput("a JPEG without a readable frame header", field="body")
    what = f"starts with {body[:8]!r}" if body else "is empty"
    raise InvalidInput(f"the body is not a PNG or JPEG image (it {what})", field="body")


def decode_frame(body: bytes, torque: float, size: tuple[int, int], max_pixels: int) -> Observation:
    """A PNG/JPEG camera frame -> masks with the library's ``casog.sim.preprocess``.

    The frame's pixels are bounded from its header before ``cv2.imdecode`` allocates them."""
    kind, w, h = image_size(body)
    if w < 1 or h < 1:
        raise InvalidInput(f"a {w}x{h} {kind.upper()} has no pixels", field="body")
    if w * h > max_pixels:
        raise TooLarge(f"a {w}x{h} {kind.upper()} frame: {w * h} pixels, more than the limit of {max_pixels}",
                       field="body")
    try:
        bgr = cv2.imdecode(np.frombuffer(body, dtype=np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        bgr = None
    if bgr is None:
        raise InvalidInput(f"the body is not a decodable {kind.upper()} image", field="body")
    vessel, wire = preprocess(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size)
    return Observation(vessel, wire, torque)


MAX_TORQUE = 1e6
"""A torque reading above this is no measurement (thresholds are ~1); it also keeps the stored float32 finite."""


def check_reading(torque: float, tip: tuple[float, float] | None, shape: tuple[int, int]) -> None:
    """Refuse, before anything is decoded, what a delivery could not store: a torque not finite or not in
    [0, MAX_TORQUE], a tip not finite or outside the (H, W) frame (−1 is the format's "unknown").

    An infinite torque would still be answered with a retract, but the episode format refuses it, and
    the delivery — the one most worth reviewing — could then never be stored. 422 names the field."""
    if not (math.isfinite(torque) and 0 <= torque <= MAX_TORQUE):
        raise InvalidInput(f"torque must be a finite number in [0, {MAX_TORQUE:g}], got {torque!r}",
                           field="torque")
    if tip is not None:
        h, w = shape
        for name, v, side in (("tip_x", tip[0], w), ("tip_y", tip[1], h)):
            if not (math.isfinite(v) and -1 <= v <= side):
                raise InvalidInput(f"{name} must be a finite pixel position in [-1, {side}], got {v!r}", field=name)


def decode_packed(obs: PackedObservation) -> Observation:
    """The JSON body's bit-packed masks (base64), each checked to be exactly an H x W mask."""
    n = obs.height * obs.width
    masks = []
    for name in ("vessel_packed", "wire_packed"):
        try:
            raw = base64.b64decode(getattr(obs, name), validate=True)
        except (binascii.Error, ValueError):
            raise InvalidInput("not valid base64", field=name) from None
        if len(raw) != (n + 7) // 8:
            raise InvalidInput(f"expected {(n + 7) // 8} bytes for a {obs.height}x{obs.width} mask, got {len(raw)}",
                               field=name)
        masks.append(unpack_mask(raw, obs.height, obs.width))
    tip = (obs.tip_x, obs.tip_y) if obs.tip_x is not None and obs.tip_y is not None else None
    return Observation(masks[0], masks[1], obs.torque, tip)


def pack_mask(mask: np.ndarray) -> bytes:
    """An (H, W) mask as ``np.packbits`` of its flattened pixels (as the episode format stores a mask)."""
    return np.packbits(mask.reshape(-1)).tobytes()


def unpack_mask(raw: bytes, h: int, w: int) -> np.ndarray:
    """The (H, W) bool mask of :func:`pack_mask`'s bytes."""
    return np.unpackbits(np.frombuffer(raw, np.uint8), count=h * w).reshape(h, w).astype(bool)
