"""Training configuration: one dataclass for every algorithm, presets, and ``key=value`` overrides.

One vocabulary everywhere: ``gamma``, ``beta``, ``w``, ``target_ema``... as in the paper's table.
A run's config is written beside its weights as config.json, and read back by ``casog.train.load``.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from typing import Any

from casog.nets import NetConfig

ALGOS = ("casog", "bc", "bcq", "cql", "casog-no-per", "casog-no-alix", "casog-no-pretrain")


@dataclass
class TrainConfig:
    """All hyperparameters of a training run (defaults: the paper's table, "Value of Hyperparameters")."""

    algo: str = "casog"
    """One of ALGOS; the ablations are CASOG with one switch changed (see ``for_algo``)."""
    seed: int = 0
    device: str = "auto"
    """"auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1"..."""
    threads: int = 0
    """torch.set_num_threads on CPU (0 = leave torch's default)."""

    pretrain_steps: int = 40_000
    """Imitation pretraining loop (Algorithm 1, lines 3–8)."""
    rl_steps: int = 50_000
    """Offline RL loop (Algorithm 1, lines 9–17)."""
    batch_size: int = 128

    lr_critic: float = 2e-4
    lr_actor: float = 1e-5
    lr_encoder: float = 2e-4
    lr_alpha: float = 2e-4
    """Not in the paper; ATAC uses the critic's learning rate for α, so do we."""
    lr_shift: float = 2e-3
    """Adam lr of A-LIX's S (betas 0.5, 0.999), official A-LIX's values; the paper gives none."""

    gamma: float = 0.9
    alpha_init: float = 1.0
    target_entropy: float = 1.0
    """H̄ of J(α), nats (ln 10 ≈ 2.30 is the uniform policy's entropy)."""
    target_ema: float = 0.05
    """Q̄ ← (1 − target_ema)·Q̄ + target_ema·Q after every step."""
    beta: float = 2.5
    """Weight of the Bellman term in J(Q)."""
    w: float = 0.5
    """Mix of target and online Q in V^π (Eq. V)."""
    nd_target: float = 0.535
    """ND̄ of J(S)."""
    pessimism_sign: str = "conservative"
    """"conservative": E[V^π(o) − Q(o,a)] (ATAC's sign); "printed": the paper's E[Q(o,a) − V^π(o)]."""
    residual_gradient: bool = True
    """Let J(Q)'s gradient flow through the online half of V^π(o') (ATAC's double-Q residual update)."""
    q_l2_bound: float = 100.0
    """ATAC's norm constraint: after every critic step each Q-head weight matrix is scaled into
    ‖W‖_F ≤ bound (ATAC's default 100; the paper gives no value). 0 disables it."""

    per: bool = True
    """Sample by the transition weights f (Eq. sample probability); False: uniform (casog-no-per)."""
    per_eps1: float = 1.0
    per_eps2: float = 20.0
    per_tau: float = 0.1
    per_k: float = 1.0

    bcq_threshold: float = 0.3
    """Discrete BCQ's τ: actions with G(a|o)/max G < τ are never bootstrapped through."""
    bcq_logit_reg: float = 1e-2
    cql_alpha: float = 1.0
    """Weight of CQL's logsumexp term (d3rlpy's default)."""

    valid_fraction: float = 0.0
    """Episodes held out (by episode, seeded by split_seed). CASOG/BCQ/CQL: 0 trains on every episode
    as the paper does; 0.2 gives the train-vs-validation TD figure. BC: the 4:1 split of the
    successful episodes whose best validation NLL selects the model (preset 0.2)."""
    split_seed: int = 0
    successful_only: bool = False
    """Train only on episodes whose outcome is success (BC, as in the paper)."""

    log_every: int = 100
    """Read the device-side running means and write a metrics line every this many steps."""
    eval_every: int = 1000
    """Every this many steps: TD error over all (and held-out) transitions; BC: validation NLL."""
    eval_batch: int = 256
    checkpoint_every: int = 5000
    """Save a resumable checkpoint (and re-seed the RNG from (seed, step)) every this many steps."""
    compile: bool = False
    """torch.compile the loss computation of ``update`` (opt-in)."""

    net: NetConfig = field(default_factory=NetConfig)

    @property
    def family(self) -> str:
        """The algorithm class that runs this config: casog, bc, bcq or cql."""
        return self.algo.split("-")[0]

    @property
    def total_steps(self) -> int:
        return self.pretrain_steps + self.rl_steps

    def phase(self, step: int) -> str:
        return "pretrain" if step < self.pretrain_steps else "rl"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net"] = self.net.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        d = dict(d)
        net = NetConfig.from_dict(d.pop("net", {}))
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        return cls(net=net, **d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def validate(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, not {self.algo!r}")
        if self.pessimism_sign not in ("conservative", "printed"):
            raise ValueError(f"pessimism_sign must be 'conservative' or 'printed', not {self.pessimism_sign!r}")
        if self.checkpoint_every % self.log_every:
            raise ValueError("checkpoint_every must be a multiple of log_every (exact resume)")
        if self.total_steps <= 0 or self.batch_size <= 0:
            raise ValueError("need a positive number of steps and batch size")


# Presets: overrides of the defaults. "net.x" keys go to NetConfig.
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's table exactly: 40k + 50k steps, batch 128, full 140×140 input.
    "paper": {},
    # ≤ 10 minutes for one CASOG run on a 2-core CPU (docs/algorithms.md has the measurements):
    # 70×70 input (max-pooled on the device), bf16 autocast + channels_last convs, batch 64.
    "cpu": {
        # 45x fewer steps than the paper: at the paper's actor lr (1e-5) the policy head barely moves in
        # 2000 steps (measured: a near-uniform forward policy, 0/50 deliveries), so the cpu preset uses
        # the critic's lr for the actor too — for every method alike (docs/algorithms.md).
        "pretrain_steps": 800, "rl_steps": 1200, "batch_size": 64, "threads": 2, "lr_actor": 2e-4,
        "log_every": 50, "eval_every": 200, "checkpoint_every": 500,
        "net.downsample": 2, "net.bf16": True, "net.channels_last": True,
    },
    # Seconds, for tests: still runs pretraining, offline RL, transition-weight updates, the dataset
    # TD evaluation and a mid-run checkpoint.
    "smoke": {
        "pretrain_steps": 6, "rl_steps": 6, "batch_size": 16, "threads": 1,
        "log_every": 2, "eval_every": 4, "eval_batch": 64, "checkpoint_every": 6,
        "net.downsample": 4, "net.hidden": 64,
    },
}


def for_algo(algo: str) -> dict[str, Any]:
    """The switches that turn the default CASOG config into ``algo`` (applied before user overrides)."""
    return {
        "casog": {},
        "casog-no-per": {"per": False},
        "casog-no-alix": {"net.alix": False},
        # "Offline RL training steps is set as 90k to keep total steps consistent" (paper, Ablation).
        "casog-no-pretrain": {"_rl_all": True},
        # Baselines run without A-LIX, which is CASOG's own component, and without PER.
        "bc": {"_pretrain_all": True, "per": False, "net.alix": False, "successful_only": True,
               "valid_fraction": 0.2},
        "bcq": {"_rl_all": True, "per": False, "net.alix": False},
        "cql": {"per": False, "net.alix": False},
    }[algo]


def make_config(algo: str = "casog", preset: str = "paper", overrides: dict[str, Any] | None = None,
                **kw: Any) -> TrainConfig:
    """The config of ``algo`` under ``preset``, then ``overrides`` ({"net.downsample": 2, ...}) and
    keyword overrides. BC trains for the preset's total steps by imitation only; BCQ and
    casog-no-pretrain for the total in the offline RL loop."""
    if preset not in PRESETS:
        raise ValueError(f"preset must be one of {sorted(PRESETS)}, not {preset!r}")
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, not {algo!r}")
    cfg = TrainConfig(algo=algo)
    cfg = apply_overrides(cfg, PRESETS[preset])
    switches = dict(for_algo(algo))
    rl_all, pre_all = switches.pop("_rl_all", False), switches.pop("_pretrain_all", False)
    if rl_all:
        switches.update(pretrain_steps=0, rl_steps=cfg.total_steps)
    if pre_all:
        switches.update(pretrain_steps=cfg.total_steps, rl_steps=0)
    cfg = apply_overrides(cfg, switches)
    cfg = apply_overrides(cfg, {**(overrides or {}), **kw})
    cfg.validate()
    return cfg


def apply_overrides(cfg: TrainConfig, overrides: dict[str, Any]) -> TrainConfig:
    """A copy of ``cfg`` with ``{"key": value, "net.key": value}`` applied; string values are parsed
    by the field's type (so the CLI's ``--set key=value`` lands here)."""
    top, net = {}, {}
    for key, value in overrides.items():
        if key.startswith("net."):
            net[key[4:]] = value
        else:
            top[key] = value
    top_fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    net_fields = {f.name: f for f in dataclasses.fields(NetConfig)}
    for k in top:
        if k not in top_fields or k == "net":
            raise ValueError(f"unknown config key {k!r}")
    for k in net:
        if k not in net_fields:
            raise ValueError(f"unknown config key 'net.{k}'")
    current_net = cfg.net
    top = {k: _parse(v, getattr(cfg, k)) for k, v in top.items()}
    net = {k: _parse(v, getattr(current_net, k)) for k, v in net.items()}
    return dataclasses.replace(cfg, net=dataclasses.replace(current_net, **net), **top)


def _parse(value: Any, like: Any) -> Any:
    """Parse a CLI string into the type of the current value ``like``."""
    if not isinstance(value, str) or isinstance(like, str):
        return tuple(value) if isinstance(like, tuple) else value
    if isinstance(like, bool):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
        raise ValueError(f"not a boolean: {value!r}")
    if isinstance(like, int):
        return int(value.replace("_", ""))
    if isinstance(like, float):
        return float(value)
    if isinstance(like, tuple):
        return tuple(type(like[0])(v) for v in value.strip("()[] ").split(",") if v)
    raise ValueError(f"cannot parse {value!r}")


def parse_set(items: list[str]) -> dict[str, str]:
    """["key=value", ...] → {"key": "value"} (values parsed later against the field types)."""
    out = {}
    for it in items:
        if "=" not in it:
            raise ValueError(f"--set expects key=value, got {it!r}")
        k, v = it.split("=", 1)
        out[k.strip()] = v.strip()
    return out
