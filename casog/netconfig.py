"""The network's architecture as data (``NetConfig``), importable without torch: the run config
(casog/train/config.py) and the service read it; casog/nets.py builds the modules from it."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from casog.sim.actions import N_ACTION_TOKENS
from casog.sim.observation import check_observation, obs_channels


@dataclass(frozen=True)
class NetConfig:
    """Architecture of the shared encoder and the heads (defaults: the paper's table)."""

    image_shape: tuple[int, int] = (140, 140)
    """(H, W) of the observations as stored; the network sees them after ``downsample``."""
    downsample: int = 1
    """Max-pool factor applied on the device before the encoder (1 = full 140×140 input). Max, not
    mean, so that a 1-pixel guidewire stays a binary 1 in the smaller image."""
    channels: tuple[int, ...] = (16, 32, 32, 32)
    kernel: int = 3
    strides: tuple[int, ...] = (2, 2, 1, 1)
    hidden: int = 256
    """Units of each hidden layer of the policy and Q MLPs."""
    hidden_layers: int = 2
    """Hidden layers per MLP head (the table's "Number of layers of MLP")."""
    n_critics: int = 2
    """Ensemble size of the Q head: 2 gives the twin Q of Eq. clipped Q."""
    alix: bool = True
    """A-LIX after every conv layer; False for the casog-no-alix ablation (identity layers)."""
    shift_init: float = 1.25
    """Initial A-LIX shift range S in pixels (official A-LIX: normalised 0.5 of a 2.5-pixel maximum)."""
    shift_max: float = 2.5
    """S is clamped to [0, shift_max] pixels (official A-LIX: pad 2 → at most ±2.5 pixels)."""
    nd_denominator: str = "neighbourhood"
    """ND's normaliser: "neighbourhood" (official A-LIX: mean squared gradient of the 8 neighbours,
    the scale the target 0.535 was tuned on) or "centre" (the paper's printed ∇ẑ(c,h,w)²)."""
    bf16: bool = False
    """bf16 for the conv part (autocast) and the heads' hidden layers (CPU with AMX, or CUDA); the
    heads' output layers, ND, the losses and the transition weights stay float32."""
    channels_last: bool = False
    """Feed the conv part in channels_last memory format."""
    observation: str = "paper"
    """What the policy sees (``casog.sim.observation``): "paper" (vessel, wire; the encoder's input is
    (o_t, o_{t−1}) as 4 channels) or "target" (also the target disc: a fifth input channel)."""

    def __post_init__(self) -> None:
        check_observation(self.observation)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> NetConfig:
        d = dict(d)
        for k in ("image_shape", "channels", "strides"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    @property
    def obs_channels(self) -> int:
        """Channels of one observation as the env gives it: 2, or 3 with the target."""
        return obs_channels(self.observation)

    @property
    def in_channels(self) -> int:
        """The encoder's input channels: [vessel, wire_t, vessel, wire_{t−1}] (+ [target])."""
        return 2 + self.obs_channels

    @property
    def input_shape(self) -> tuple[int, int]:
        h, w = self.image_shape
        return h // self.downsample, w // self.downsample

    @property
    def conv_out_shape(self) -> tuple[int, int, int]:
        h, w = self.input_shape
        for s in self.strides:
            h, w = (h - self.kernel) // s + 1, (w - self.kernel) // s + 1
        return self.channels[-1], h, w

    @property
    def feature_dim(self) -> int:
        c, h, w = self.conv_out_shape
        return c * h * w + N_ACTION_TOKENS
