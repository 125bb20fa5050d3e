"""Training configuration: one dataclass for every algorithm, presets, and ``key=value`` overrides.

One vocabulary everywhere: ``gamma``, ``beta``, ``w``, ``target_ema``... as in the paper's table.

The resolved ``TrainConfig`` is the run spec: it crosses a process boundary once, serialised whole
(:meth:`TrainConfig.save` → ``casog train --spec FILE`` → :meth:`TrainConfig.load`), as the service's job
row keeps it and hands it to its worker's trainer. A run writes the config it ran beside its weights as
``config.json`` (the same schema, with the model format marker), which is a spec again.
"""

from __future__ import annotations

import dataclasses
import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from casog.files import atomic_write_text
from casog.netconfig import NetConfig
from casog.train.names import ALGOS

MODEL_FORMAT_KEY = "format"
"""The key a run's ``config.json`` adds to the config (``casog-model-v1``); not a config field."""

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
    precision: str = "auto"
    """"auto": bf16 convs and hidden layers + channels_last where the device has a bf16 matrix unit
    (CPU AMX, CUDA), float32 elsewhere; "bf16"; "fp32". Resolved into net.bf16/net.channels_last when
    training starts (casog/train/runtime.py), so config.json records what ran."""

    pretrain_steps: int = 40_000
    """Imitation pretraining loop (Algorithm 1, lines 3–8)."""
    rl_steps: int = 50_000
    """Offline RL loop (Algorithm 1, lines 9–17)."""
    batch_size: int = 128

    lr_critic: float = 2e-4
    lr_actor: float = 1e-5
    """The policy head's rate in offline RL (the paper's actor rate: two timescales with the critic)."""
    lr_imitation: float = 1e-5
    """The policy head's rate under imitation: CASOG's and CQL's pretraining, BC, BCQ's generative
    model G. The paper gives one actor rate (1e-5), so the default is that; a shorter budget raises
    this one alone and keeps the RL actor/critic ratio."""
    lr_encoder: float = 2e-4
    lr_alpha: float = 2e-4
    """Adam lr of log α (not in the paper). Adam moves log α by at most ~lr per step: 2e-4 lets α
    cross e^±10 in the paper's 50k RL steps; a short budget needs a larger rate (the cpu preset)."""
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
    """"conservative": E[V(o) − Q(o,a)] (ATAC's sign); "printed": the paper's E[Q(o,a) − V^π(o)]."""
    pessimism_value: str = "online"
    """V(o) of the pessimism term. "online": ATAC's relative term on each online critic,
    Σ_i E[π(o)ᵀQ_i(o) − Q_i(o,a)]; "mixed": the paper's V^π(o) of Eq. V (w·πᵀQ̄ + (1 − w)·πᵀQ, its Q̄
    half without gradient) against min_i Q_i(o,a); "logsumexp": CQL(H)'s soft maximum on each online
    critic, Σ_i E[log Σ_a exp Q_i(o,a) − Q_i(o,a)], which pushes down every action by its softmax
    weight in Q, not only those π takes (a departure, docs/algorithms.md)."""
    pretrain_encoder: str = "summed"
    """How pretraining steps the encoder. "summed": one Adam step on ∇J_im + ∇J(Q) (the paper: "the
    gradient from policy is used to update the encoder together with the gradient from Q-function");
    "separate": a step of each loss, with one Adam state per loss; "imitation": the encoder learns from
    ∇J_im alone and the Q head trains on detached features (a departure from the paper,
    docs/algorithms.md). The offline-RL loop is the same for all three."""
    pretrain_critic: str = "joint"
    """When pretraining's J(Q) steps run. "joint": at every imitation step (Algorithm 1). "after" (read
    only with ``pretrain_encoder="imitation"`` and ``rl_encoder="frozen"``, else it is "joint"): then no
    J(Q) gradient reaches the encoder or π in pretraining, so the imitation track does not depend on
    the critic; the ``pretrain_steps``
    imitation steps then run alone (J_im, as fast as BC), and the same number of J(Q) steps follow on
    the final encoder's features (cached where ``rl_feature_cache`` allows) with the final π, before
    offline RL. The encoder and π at the end of pretraining are the same; only the critic's steps
    are reordered (docs/algorithms.md). The phases are "pretrain", "critic", "rl"."""
    pretrain_critic_steps: int = 0
    """How many J(Q) steps follow imitation where ``pretrain_critic="after"`` is read; 0: as many as
    ``pretrain_steps`` (the paper's count: one J(Q) step per pretraining step). Fewer leave more of a
    fixed budget to imitation (a departure, docs/algorithms.md)."""
    alix_pretrain: bool = True
    """A-LIX's random shift in imitation pretraining too (the paper: A-LIX throughout). False: the A-LIX
    layers are identities in pretraining and shift only in offline RL (a departure, docs/algorithms.md:
    at 70×70 the initial S = 1.25 px keeps the imitation from reading the tip)."""
    alix_adapt: str = "rl"
    """Where J(S) adapts A-LIX's S. "rl": in offline RL only, frozen in pretraining (the paper: "α, S,
    and transition weights are frozen in imitation pretraining loop"); J(S) reads the ND of the
    gradient that reaches the last A-LIX layer, so with ``rl_encoder="frozen"`` no gradient does and
    S stays at ``net.shift_init`` for the whole run (a fixed-shift augmentation). "encoder": after
    every step whose backward reaches the encoder, wherever that is — pretraining (J_im, with J(Q)
    where it trains the encoder) and offline RL where J(Q) trains it; where the encoder is frozen
    (``rl_encoder="frozen"`` in offline RL, pretraining's "critic" phase) no gradient reaches it and
    S has nothing to adapt (a departure, docs/algorithms.md; the cpu preset's, so that its "with
    A-LIX" variant adapts S in the imitation that trains its encoder)."""
    rl_encoder: str = "critic"
    """Who trains the encoder in offline RL. "critic": J(Q), with π on detached features (the paper,
    SAC-AE's rule); "frozen": nobody — the encoder keeps its pretrained weights and both heads learn on
    its features (a departure, docs/algorithms.md: J(Q) otherwise rewrites the features under a
    policy head that moves at 1e-5)."""
    rl_feature_cache: bool = True
    """With ``rl_encoder="frozen"`` and no A-LIX, compute the frozen encoder's features of every
    transition once at the phase change and train the heads on them (Q̄'s encoder is set to the frozen
    encoder then: its EMA would approach it anyway). False: the encoder runs at every step and Q̄'s
    encoder keeps its EMA lag. The two give the same losses up to float rounding once Q̄'s encoder has
    caught up (docs/algorithms.md)."""
    actor_imitation: float = 0.0
    """λ of J(π) + λ·J_im in offline RL (TD3+BC's behaviour term; 0: the paper's J(π) alone)."""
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
    bcq_encoder: str = "summed"
    """Who trains BCQ's encoder. "summed": the Huber TD and G's loss together (Fujimoto et al.'s shared
    network); "imitation": G's loss alone, the Q head on detached features (a departure,
    docs/algorithms.md)."""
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
    curve_every: int = 0
    """The learning curve (casog/train/curve.py; ``casog train --eval-every``): every this many steps,
    and at the end of imitation and of the run, the current policy delivers ``curve_n`` times in the
    simulator, once per ``curve_selections``; a "curve" line of metrics.jsonl each. 0: no curve. Not
    ``eval_every``, which times the TD evaluation. Does not change the training's random stream."""
    curve_n: int = 50
    """Deliveries per curve point and selection."""
    curve_seed: int = 1000
    """Evaluation seed of the curve's deliveries: disjoint from the reported seeds (1–3) and the
    pilots' (100–103); the curve is for watching a run, never for choosing reported figures."""
    curve_selections: tuple[str, ...] = ("greedy", "controls")
    """How the curve's policy picks each action (``casog.evaluate.SELECTIONS``): the argmax (the
    paper's evaluation) and the per-control mode."""
    compile: bool = False
    """torch.compile the loss computation of ``update`` (opt-in)."""
    tensorboard: bool = True
    """Also write every metrics line as TensorBoard scalars to ``<run>/tensorboard/`` (tag
    "<kind>/<key>", e.g. "train/critic", "eval/td_train"); a no-op when the ``tensorboard`` package
    is not installed (optional extra ``[tensorboard]``)."""

    net: NetConfig = field(default_factory=NetConfig)

    @property
    def family(self) -> str:
        """The algorithm class that runs this config: casog, bc, bcq or cql."""
        return self.algo.split("-")[0]

    @property
    def critic_steps(self) -> int:
        """Pretraining's J(Q) steps that run after imitation (``pretrain_critic="after"``), else 0. Also 0
        for BC (no critic), and where J(Q) trains the encoder (any other ``pretrain_encoder`` or
        ``rl_encoder`` than "imitation" and "frozen"): there the critic can only learn jointly."""
        after = self.pretrain_critic == "after" and (self.pretrain_encoder, self.rl_encoder) == ("imitation", "frozen")
        if not after or self.family == "bc":
            return 0
        return self.pretrain_critic_steps or self.pretrain_steps

    @property
    def total_steps(self) -> int:
        return self.pretrain_steps + self.critic_steps + self.rl_steps

    def phase(self, step: int) -> str:
        """"pretrain" (imitation, with J(Q) unless "after"), "critic" (J(Q) alone, "after"), "rl"."""
        if step < self.pretrain_steps:
            return "pretrain"
        return "critic" if step < self.pretrain_steps + self.critic_steps else "rl"

    def to_dict(self) -> dict:
        d = asdict(self)
        d["net"] = self.net.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        """The inverse of :meth:`to_dict`; a run's ``config.json`` is read as it is (its model format
        marker is not a field). Unknown keys are refused."""
        d = dict(d)
        d.pop(MODEL_FORMAT_KEY, None)
        net = NetConfig.from_dict(d.pop("net", {}))
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown config keys: {sorted(unknown)}")
        if "curve_selections" in d:  # a JSON list
            d["curve_selections"] = tuple(d["curve_selections"])
        return cls(net=net, **d)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)

    def save(self, path: str | os.PathLike) -> None:
        """Write the run spec (atomically): what ``casog train --spec`` reads."""
        atomic_write_text(path, self.to_json() + "\n")

    @classmethod
    def load(cls, path: str | os.PathLike) -> TrainConfig:
        """A run spec (:meth:`save`) or a run's ``config.json``; unknown keys are refused."""
        d = json.loads(Path(path).read_text())
        if not isinstance(d, dict):
            raise ValueError(f"{path}: a run spec is a JSON object, not {type(d).__name__}")
        return cls.from_dict(d)

    def validate(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, not {self.algo!r}")
        choices = {"pessimism_sign": ("conservative", "printed"), "pessimism_value": ("online", "mixed", "logsumexp"),
                   "pretrain_encoder": ("summed", "separate", "imitation"),
                   "rl_encoder": ("critic", "frozen"), "pretrain_critic": ("joint", "after"),
                   "alix_adapt": ("rl", "encoder"),
                   "bcq_encoder": ("summed", "imitation"), "precision": ("auto", "bf16", "fp32")}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {allowed}, not {getattr(self, name)!r}")
        if self.checkpoint_every % self.log_every:
            raise ValueError("checkpoint_every must be a multiple of log_every (exact resume)")
        if self.pessimism_value == "logsumexp" and self.pessimism_sign != "conservative":
            raise ValueError('pessimism_value="logsumexp" is CQL(H)\'s term: it needs pessimism_sign="conservative"')
        if self.pretrain_critic_steps < 0:
            raise ValueError("pretrain_critic_steps must be >= 0")
        if self.actor_imitation < 0:
            raise ValueError("actor_imitation must be >= 0")
        if self.curve_every < 0 or self.curve_n <= 0:
            raise ValueError("curve_every must be >= 0 and curve_n > 0")
        if self.curve_every:
            from casog.evaluate import SELECTIONS

            bad = [s for s in self.curve_selections if s not in SELECTIONS]
            if bad or not self.curve_selections:
                raise ValueError(f"curve_selections must be some of {SELECTIONS}, not {self.curve_selections!r}")
        if self.total_steps <= 0 or self.batch_size <= 0:
            raise ValueError("need a positive number of steps and batch size")


# Presets: overrides of the defaults. "net.x" keys go to NetConfig. Their names are also in
# casog.train.names.PRESET_NAMES (the command line's help lists them without importing this module).
PRESETS: dict[str, dict[str, Any]] = {
    # The paper's table exactly: 40k + 50k steps, batch 128, full 140×140 input.
    "paper": {},
    # The paper's method and budget at the cpu preset's input size (issue 30, B): CASOG as printed —
    # J_im + J(Q) summed into the encoder in pretraining, J(Q) training the encoder in offline RL, no
    # behaviour term (λ = 0), critic 2e-4 against actor 1e-5 (two timescales), one actor rate 1e-5
    # for imitation too, α's rate 2e-4, H̄ = 1.0, A-LIX on in both loops with S adapted by J(S) in
    # offline RL and frozen in pretraining, PER — at 40k imitation + 50k offline-RL steps. What
    # differs from "paper" is what the input size forces, and the batch: 70×70 input (max-pooled
    # once, as "cpu"), A-LIX's shift halved with it (S₀ = 0.625 px, S ≤ 1.25 px: the same fraction of
    # the feature map as the paper's 1.25 / 2.5 px at 140×140, as the "with A-LIX" row scaled it), and
    # batch 64 (the cpu preset's; the paper's is 128). Checkpoints every 2k steps, so a killed run
    # (≈ 5.5 h of one core here, docs/algorithms.md) loses little.
    "paper70": {
        "batch_size": 64, "net.downsample": 2, "net.shift_init": 0.625, "net.shift_max": 1.25,
        "checkpoint_every": 2000,
    },
    # Minutes for one CASOG run on a 2-core CPU (docs/algorithms.md, "How long a cpu run takes"):
    # 70×70 input (max-pooled once, on the device), batch 64, precision auto (bf16 + channels_last on
    # AMX), the update compiled (1.2× here, ~40 s of compiling per loop). 10k imitation steps: the
    # smallest budget at which BC read the tip; what is left of the budget goes to offline RL.
    # Imitation is faster (2e-4), and α's rate is raised so that α can reach its range within the budget.
    # CASOG's own departures at this budget, chosen on seed 100 (docs/results/pilots.md, "Pilot on
    # seed 100 (2)"; docs/algorithms.md): its encoder learns from imitation alone and is kept in offline
    # RL, A-LIX is off (at 70×70 its 1.25-px shift kept the imitation from reading the tip), and J(π)
    # carries TD3+BC's behaviour term (λ = 8 ≈ E|Q|/2.5) with H̄ = 0.5 (the pretrained entropy, ~0.6).
    # BC reads none of these keys; CQL reads pretrain_encoder and rl_encoder (its pretraining is
    # CASOG's; on seed 100 CQL delivered 80 % greedy with them against 14 % at the end of the paper's
    # pretraining, docs/results/pilots.md, "Pilot on seed 100 (3)"). BCQ's encoder learns from G's
    # loss alone, the same rule (bcq_encoder; chosen on seed 100, "Pilot on seed 100 (4)"). With that
    # encoder rule pretraining's J(Q) steps run after imitation, on cached features (pretrain_critic:
    # the same encoder and π, a better critic; "Pilot on seed 100 (6)"). The RL actor's rate is
    # 2.5e-4, the paper's bound on its total movement (lr × steps = 1e-5 × 50k) at 2k steps: a departure
    # from the paper's two timescales, chosen on seeds 101–103 ("Pilot on seeds 101–103 (10)": 81.2 %
    # greedy against 58.0 % at 1e-5, paired on the same pretraining; most of it is more imitation, λ = 8).
    # Its CASOG is therefore labelled "CASOG + BC term (cpu)" in tables (casog/reproduce.py). With
    # A-LIX switched on (--set net.alix=true, the "with A-LIX" variant) S adapts where its encoder
    # learns, i.e. in imitation (alix_adapt="encoder"; issue 30: before, it never adapted).
    "cpu": {
        "pretrain_steps": 10_000, "rl_steps": 2_000, "batch_size": 64, "threads": 2, "compile": True,
        "lr_imitation": 2e-4, "lr_actor": 2.5e-4, "lr_alpha": 3e-3,
        "pretrain_encoder": "imitation", "rl_encoder": "frozen", "pretrain_critic": "after", "actor_imitation": 8.0,
        "target_entropy": 0.5, "net.alix": False, "alix_adapt": "encoder",
        "bcq_encoder": "imitation",
        "log_every": 100, "eval_every": 1000, "checkpoint_every": 1000,
        "net.downsample": 2,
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
        # Nothing pretrained to keep, so J(Q) trains the encoder (rl_encoder="frozen" would freeze a
        # random one).
        "casog-no-pretrain": {"_rl_all": True, "rl_encoder": "critic"},
        # Baselines run without A-LIX, which is CASOG's own component, and without PER.
        "bc": {"_pretrain_all": True, "per": False, "net.alix": False, "successful_only": True,
               "valid_fraction": 0.2},
        "bcq": {"_rl_all": True, "per": False, "net.alix": False},
        # CQL reads CASOG's encoder switches (pretrain_encoder, rl_encoder) from the preset: "the same
        # imitation pretraining as CASOG" (paper), the same encoder rule (cpu: chosen on seed 100).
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
    budget = cfg.pretrain_steps + cfg.rl_steps  # the critic's reordered steps are not imitation or RL steps
    if rl_all:
        switches.update(pretrain_steps=0, rl_steps=budget)
    if pre_all:
        switches.update(pretrain_steps=budget, rl_steps=0)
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
