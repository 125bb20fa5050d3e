"""Evaluation as in the paper's "Results": N deliveries per seed in the simulator, over several seeds.

For each seed: success rate; backward steps (number of backward translations in a *successful*
delivery) mean and standard deviation over the successful deliveries; episode reward mean and
standard deviation over all deliveries. The table reports each per-seed figure as mean ± std over the
seeds (so "Backward Steps STD 12.51 ± 2.14" is the across-seed spread of the within-seed STD). The
"Human" row comes from the dataset itself, without a spread (paper: six deliveries per volunteer are
too few).

All N deliveries of a seed run in lockstep, so the policy sees one batch per time step.

On many phantoms (:func:`evaluate_model` with ``phantoms``, ``casog eval --phantoms``) each (phantom,
seed) pair is one :class:`SeedResult`, and the summary's figures are means over all of them; a model
trained with ``observation="target"`` is sent to each phantom's own target, marked in its observation.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from casog.data.episode import Episode
from casog.data.stats import BACKWARD, episode_stats
from casog.sim.env import GuidewireDeliveryEnv
from casog.sim.phantom import Phantom
from casog.sim.physics import SimParams

BatchPolicy = Callable[[np.ndarray, np.ndarray | None, np.ndarray | None], np.ndarray]
"""(obs (N,C,H,W), prev_obs (N,C,H,W) | None, prev_action (N,) | None) -> actions (N,); C = 2, or 3 with
the target channel."""


@dataclass(frozen=True)
class SimDelivery:
    """One delivery in the simulator under the evaluated policy (:func:`simulate_deliveries`); the robot's
    counterpart, as the bridge sees it, is :class:`casog.bridge.BridgeDelivery`."""

    seed: int
    success: bool
    outcome: str
    steps: int
    backward_steps: int
    reward: float
    failed_at: int = -1
    """A failed delivery: the index of the correct path's first bifurcation it did not get past (where it
    turned wrongly, or the one ahead of where it stopped; ``Phantom.bifurcation_ahead``); −1 for a success."""
    failed_kind: str = ""
    """That bifurcation's kind: "two-way", "triple" or "past the last"; "" for a success."""


@dataclass(frozen=True)
class SeedResult:
    seed: int
    success_rate: float
    backward_mean: float  # over successful deliveries (nan when none succeeded)
    backward_std: float
    reward_mean: float
    reward_std: float
    deliveries: list[SimDelivery] = field(default_factory=list, repr=False)
    phantom: str = ""
    """The phantom's id when the evaluation spans phantoms; "" for the one phantom of an evaluation."""


def simulate_deliveries(act: BatchPolicy, n: int, seed: int, phantom: Phantom | None = None,
                        params: SimParams | None = None, observation: str = "paper") -> list[SimDelivery]:
    """``n`` deliveries from the env's random initial states (seeded ``seed``), the policy batched, to the
    phantom's target; ``observation`` is what the policy sees (``casog.sim.observation``)."""
    phantom = phantom or Phantom.default()
    envs = [GuidewireDeliveryEnv(phantom, params, observation=observation) for _ in range(n)]
    seeds = np.random.SeedSequence(seed).generate_state(n)
    obs = np.stack([env.reset(seed=int(s))[0] for env, s in zip(envs, seeds, strict=True)])
    prev_obs = obs.copy()
    prev_action = np.full(n, -1, dtype=np.int64)  # −1: the start token
    active = np.ones(n, dtype=bool)
    rewards = np.zeros(n)
    steps = np.zeros(n, dtype=np.int64)
    backward = np.zeros(n, dtype=np.int64)
    outcome = [""] * n
    failed = [(-1, "")] * n
    first = True
    while active.any():
        idx = np.flatnonzero(active)
        a = np.asarray(act(obs[idx], None if first else prev_obs[idx], None if first else prev_action[idx]))
        first = False
        for j, i in enumerate(idx):
            o, r, term, trunc, info = envs[i].step(int(a[j]))
            prev_obs[i], obs[i], prev_action[i] = obs[i], o, a[j]
            rewards[i] += r
            steps[i] += 1
            backward[i] += int(BACKWARD[a[j]])
            if term or trunc:
                active[i] = False
                outcome[i] = info["outcome"]
                if outcome[i] != "success":
                    failed[i] = envs[i].phantom.bifurcation_ahead(info["tip_node"])
    return [SimDelivery(seed, outcome[i] == "success", outcome[i], int(steps[i]), int(backward[i]), float(rewards[i]),
                        *failed[i]) for i in range(n)]


def summarise_seed(seed: int, deliveries: list[SimDelivery], phantom: str = "") -> SeedResult:
    ok = [d.backward_steps for d in deliveries if d.success]
    rew = [d.reward for d in deliveries]
    return SeedResult(seed, float(np.mean([d.success for d in deliveries])),
                      float(np.mean(ok)) if ok else math.nan, float(np.std(ok)) if ok else math.nan,
                      float(np.mean(rew)), float(np.std(rew)), deliveries, phantom)


def evaluate(act: BatchPolicy, n: int = 50, seeds: Sequence[int] = (0, 1, 2), phantom: Phantom | None = None,
             params: SimParams | None = None, observation: str = "paper",
             phantoms: Sequence[Phantom] | None = None) -> list[SeedResult]:
    """Each seed's ``n`` deliveries on ``phantom`` (default: the default phantom), or, with ``phantoms``,
    on each of them in turn (results in phantom order, then seed order, each naming its phantom)."""
    if phantoms is None:
        return [summarise_seed(s, simulate_deliveries(act, n, s, phantom, params, observation)) for s in seeds]
    return [summarise_seed(s, simulate_deliveries(act, n, s, ph, params, observation), ph.id)
            for ph in phantoms for s in seeds]


def evaluate_model(model_dir: str, n: int = 50, seeds: Sequence[int] = (0, 1, 2), device: str = "cpu",
                   phantom: Phantom | None = None, selection: str = "greedy",
                   phantoms: Sequence[Phantom] | None = None) -> list[SeedResult]:
    """Evaluate a trained model folder: greedy actions by default (the paper does not say whether it
    sampled; the greedy action is the usual deterministic evaluation); ``selection`` (``SELECTIONS``)
    ``sampled`` draws from π, ``controls`` takes the per-control mode. ``phantoms``: on each of these
    instead of ``phantom`` (e.g. ``generated_phantoms(HELD_OUT_PHANTOM_SEEDS)``)."""
    from casog.train.policy import Policy

    policy = Policy.load(model_dir, device=device, selection=selection, seed=int(seeds[0]) if len(seeds) else 0)
    return evaluate(lambda o, po, pa: policy.act_batch(o, po, pa)[0], n, seeds, phantom,
                    observation=policy.observation, phantoms=phantoms)


def generated_phantoms(seeds: Sequence[int]) -> list[Phantom]:
    """``Phantom.generate(s)`` for each seed (e.g. ``casog.sim.phantom_sets.HELD_OUT_PHANTOM_SEEDS``)."""
    return [Phantom.generate(int(s)) for s in seeds]


def dataset_phantoms(root: str | os.PathLike) -> list[Phantom]:
    """The phantoms a dataset folder (``casog.data.dataset``: ``phantoms/<id>.json`` + ``.png``, ``*.npz``)
    was recorded in, each sent to every target its episodes went to (``meta.target``, else the phantom's
    own: ``casog.data.transitions.episode_phantom``), in id then target-node order: what a policy trained on
    the folder has seen, whatever the phantoms are (generated, registered from a mask image, the default).
    A folder without episodes gives each of its phantoms with its own target. Reads only the episodes'
    ``meta``. Raises ``FileNotFoundError`` when the folder holds no phantom, and
    ``casog.data.episode.EpisodeFormatError`` for an episode whose phantom or target the folder cannot give."""
    from casog.data.episode import EpisodeFormatError, load_meta
    from casog.data.transitions import meta_phantom
    from casog.sim.errors import PhantomError

    root = Path(root)
    files = sorted((root / "phantoms").glob("*.json"))
    if not files:
        raise FileNotFoundError(f"{root}: no phantoms/<id>.json here (not a dataset folder?)")
    phantoms = {ph.id: ph for ph in map(Phantom.load, files)}
    episodes = sorted(root.glob("*.npz"))
    goals = {} if episodes else {(ph.id, ph.target_node): ph for ph in phantoms.values()}
    for path in episodes:
        meta = load_meta(path)
        try:
            ph = meta_phantom(meta, phantoms)
        except KeyError:
            raise EpisodeFormatError(path, "meta.phantom_id",
                                     f"phantom {meta['phantom_id']!r} not found in {root / 'phantoms'}") from None
        except PhantomError as e:
            raise EpisodeFormatError(path, "meta.target", str(e)) from None
        goals.setdefault((ph.id, ph.target_node), ph)
    return [goals[k] for k in sorted(goals)]


def phantoms_from(paths: Sequence[str | os.PathLike]) -> list[Phantom]:
    """``casog eval --phantoms-from``: each path a dataset folder (:func:`dataset_phantoms`) or a phantom
    file (``<id>.json`` beside its ``.png``: :meth:`Phantom.load`, to its own target); a (phantom, target)
    pair named twice is evaluated once. Raises ``FileNotFoundError`` or ``ValueError`` saying which path."""
    out: dict[tuple[str, int], Phantom] = {}
    for p in map(Path, paths):
        if p.is_dir():
            found = dataset_phantoms(p)
        elif p.is_file() and p.suffix == ".json":
            found = [Phantom.load(p).check()]
        else:
            raise FileNotFoundError(f"{p}: neither a dataset folder nor a phantom file (<id>.json)")
        for ph in found:
            out.setdefault((ph.id, ph.target_node), ph)
    return list(out.values())


@dataclass(frozen=True)
class TableRow:
    """One row of the paper's table "Performance of CASOG and baselines" (mean, std over seeds)."""

    method: str
    success: tuple[float, float]
    backward_mean: tuple[float, float]
    backward_std: tuple[float, float]
    reward_mean: tuple[float, float]
    reward_std: tuple[float, float]
    hours: tuple[float, float] | None = None
    seeds: int = 0


def _ms(values: list[float]) -> tuple[float, float]:
    v = [x for x in values if not math.isnan(x)]
    return (float(np.mean(v)), float(np.std(v))) if v else (math.nan, math.nan)


def table_row(method: str, results: list[SeedResult], hours: list[float] | None = None) -> TableRow:
    return TableRow(method, _ms([r.success_rate for r in results]), _ms([r.backward_mean for r in results]),
                    _ms([r.backward_std for r in results]), _ms([r.reward_mean for r in results]),
                    _ms([r.reward_std for r in results]), _ms(hours) if hours else None, len(results))


def human_row(episodes: list[Episode]) -> TableRow:
    """The "Human" row from the demonstrations themselves (no spread over seeds)."""
    stats = [episode_stats(e) for e in episodes]
    ok = [s.backward_steps for s in stats if s.success]
    rew = [s.reward for s in stats]
    nan = math.nan
    return TableRow("Human", (float(np.mean([s.success for s in stats])), nan),
                    (float(np.mean(ok)) if ok else nan, nan), (float(np.std(ok)) if ok else nan, nan),
                    (float(np.mean(rew)), nan), (float(np.std(rew)), nan), None, 0)


def _cell(v: tuple[float, float] | None, pct: bool = False) -> str:
    if v is None or math.isnan(v[0]):
        return "\\"
    m, s = (100 * v[0], 100 * v[1]) if pct else v
    unit = "%" if pct else ""
    return f"{m:.2f}{unit}" if math.isnan(s) else f"{m:.2f}{unit} ± {s:.2f}{unit}"


def format_results(rows: list[TableRow]) -> str:
    """Markdown in the paper's layout."""
    lines = ["| Method | Success rate | Backward steps mean | Backward steps STD | Episode reward mean | "
             "Episode reward STD | Time/hours |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r.method} | {_cell(r.success, True)} | {_cell(r.backward_mean)} | {_cell(r.backward_std)} | "
                     f"{_cell(r.reward_mean)} | {_cell(r.reward_std)} | {_cell(r.hours)} |")
    return "\n".join(lines)


def results_csv(rows: list[TableRow]) -> str:
    cols = ["method", "success_mean", "success_std", "backward_mean_mean", "backward_mean_std",
            "backward_std_mean", "backward_std_std", "reward_mean_mean", "reward_mean_std",
            "reward_std_mean", "reward_std_std", "hours_mean", "hours_std", "seeds"]
    out = [",".join(cols)]
    for r in rows:
        h = r.hours or (math.nan, math.nan)
        vals = [r.method, *r.success, *r.backward_mean, *r.backward_std, *r.reward_mean, *r.reward_std, *h, r.seeds]
        out.append(",".join(str(v) if isinstance(v, str | int) else f"{v:.6g}" for v in vals))
    return "\n".join(out) + "\n"


def _finite(v: float | None) -> float | None:
    """JSON has no NaN (and PostgreSQL's JSON refuses it): a figure with no value is null."""
    return None if v is None or math.isnan(v) else float(v)


def _nan(v: float | None) -> float:
    return math.nan if v is None else float(v)


SELECTIONS = ("greedy", "sampled", "controls")
"""How a policy picks its action from π (``casog.train.policy.Policy(selection=...)``): ``greedy``, the
argmax (the paper's evaluation); ``sampled``, a draw; ``controls``, the per-control mode (each gamepad
control by its own marginal: ``casog.train.policy.controls_mode``)."""


def selection_suffix(selection: str) -> str:
    """How file names tell a selection's results apart: ``""`` for greedy, else ``-sampled``, ``-controls``."""
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, not {selection!r}")
    return "" if selection == "greedy" else f"-{selection}"


@dataclass(frozen=True)
class EvalReport:
    """One model's evaluation: the one JSON schema of ``casog eval --json``, of each (method, seed)
    result that ``casog reproduce`` keeps in ``results/``, and of the service's evaluation rows.

    The summary is the model's row of the paper's table (:func:`table_row`) without the spread over
    seeds, except for the success rate's; ``per_seed`` holds every seed's result with its deliveries.
    """

    n_episodes: int
    """Deliveries over all seeds."""
    seeds: list[int]
    success_rate: float
    """Mean over the seeds of each seed's success rate."""
    success_rate_std: float | None
    """Standard deviation over the seeds (0 for one seed)."""
    backward_steps_mean: float | None
    """Mean over the seeds of each seed's mean backward steps of a successful delivery (None: none)."""
    backward_steps_std: float | None
    """Mean over the seeds of each seed's within-seed STD of them."""
    episode_reward_mean: float
    episode_reward_std: float
    """Mean over the seeds of each seed's within-seed STD of the episode reward."""
    torque_stop_rate: float
    """Share of all deliveries that ended in a torque stop (the deployment gate reads it)."""
    outcomes: dict[str, int]
    """Deliveries by how they ended (success, torque, ...)."""
    per_seed: list[SeedResult]
    training_hours: float | None = None
    """Training wall time, when the writer knows it (``casog reproduce``, the service's worker)."""
    selection: str = "greedy"
    """How the policy chose each action (``SELECTIONS``): its argmax (the paper's evaluation), a draw
    from π or the per-control mode. A report written before this field existed is greedy."""
    phantoms: list[str] = field(default_factory=list)
    """The phantoms' ids when the evaluation spans phantoms (each ``per_seed`` entry names its own); empty
    for the one phantom of an evaluation."""

    def __post_init__(self) -> None:
        if self.selection not in SELECTIONS:
            raise ValueError(f"selection must be one of {SELECTIONS}, not {self.selection!r}")

    @classmethod
    def of(cls, results: list[SeedResult], training_hours: float | None = None,
           selection: str = "greedy") -> EvalReport:
        row = table_row("", results)
        ends = [d.outcome for r in results for d in r.deliveries]
        phantoms = list(dict.fromkeys(r.phantom for r in results if r.phantom))
        seeds = list(dict.fromkeys(r.seed for r in results)) if phantoms else [r.seed for r in results]
        return cls(n_episodes=len(ends), seeds=seeds, success_rate=row.success[0],
                   success_rate_std=_finite(row.success[1]),
                   backward_steps_mean=_finite(row.backward_mean[0]), backward_steps_std=_finite(row.backward_std[0]),
                   episode_reward_mean=row.reward_mean[0], episode_reward_std=_finite(row.reward_std[0]) or 0.0,
                   torque_stop_rate=ends.count("torque") / max(1, len(ends)),
                   outcomes={o: ends.count(o) for o in sorted(set(ends))}, per_seed=list(results),
                   training_hours=training_hours, selection=selection, phantoms=phantoms)

    def to_dict(self) -> dict:
        """JSON-ready: NaN as None; ``training_hours`` only when known; ``phantoms`` (and each seed's
        ``phantom``) only when the evaluation spans phantoms."""
        d = asdict(self)
        d["per_seed"] = [{**asdict(r), **{k: _finite(getattr(r, k)) for k in _SEED_FIGURES}} for r in self.per_seed]
        if self.training_hours is None:
            del d["training_hours"]
        if not self.phantoms:  # one phantom: the schema as before phantoms existed
            del d["phantoms"]
            for r in d["per_seed"]:
                del r["phantom"]
        return d

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    @classmethod
    def from_dict(cls, d: dict) -> EvalReport:
        d = dict(d)
        d["per_seed"] = [SeedResult(**{**r, **{k: _nan(r[k]) for k in _SEED_FIGURES},
                                       "deliveries": [SimDelivery(**x) for x in r.get("deliveries", [])]})
                         for r in d.get("per_seed", [])]
        return cls(**d)


_SEED_FIGURES = ("backward_mean", "backward_std", "reward_mean", "reward_std", "success_rate")
