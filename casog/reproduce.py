"""Reproduce the paper's table "Performance of CASOG and baselines" and its TD-error figures.

Every method and ablation is trained for each seed and evaluated with the paper's protocol
(``casog.evaluate``: N deliveries per seed). Resumable: each (method, seed) result is saved in
``OUT/results/`` when it finishes and skipped on a rerun, and an interrupted training run resumes from
its checkpoint, so a long reproduction can be spread over several invocations.

Outputs in ``OUT/``: ``table.md`` and ``table.csv`` (the paper's layout, plus the "Human" row from the
dataset), ``td_curves.png`` (TD error over all transitions during training, per method: the paper's
Fig. "TD error during training"), ``td_by_tip.png`` (mean TD error by tip position over the phantom:
Fig. "TD error with different distal tip positions"), ``td_train_valid.png`` (TD error on the training
and the held-out fifth, with and without A-LIX: Fig. "TD error on the training set and the valid set"),
``alix_shift.png`` (A-LIX's S and ND), ``diagnosis.png`` (Q scale, entropy, α and the greedy actions
at the bifurcations, per method) and, where the runs kept a learning curve (``--set curve_every=K``),
``learning_curves.png`` (success rate in the simulator against the training step, per method and
selection: :func:`learning_curve_figure`).

Rows are labelled by what the preset trains: at ``cpu`` CASOG carries TD3+BC's behaviour term, a frozen
encoder and no A-LIX, so its rows read "CASOG + BC term (cpu)" (:func:`method_label`).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from casog.evaluate import (
    EvalReport,
    SeedResult,
    SimDelivery,
    TableRow,
    evaluate_model,
    format_results,
    human_row,
    results_csv,
    selection_suffix,
    table_row,
)
from casog.files import atomic_write_text

METHODS: tuple[tuple[str, str], ...] = (
    ("CASOG (ours)", "casog"),
    ("BC", "bc"),
    ("BCQ", "bcq"),
    ("CQL", "cql"),
    ("CASOG w/o PER", "casog-no-per"),
    ("CASOG w/o A-LIX", "casog-no-alix"),
    ("CASOG w/o pretraining", "casog-no-pretrain"),
)
MAIN_ALGOS = ("casog", "bc", "bcq", "cql")
"""The rows above "Human" in the paper's table; the ablations follow it."""
PRESET_CASOG = {"cpu": "CASOG + BC term (cpu)", "paper70": "CASOG as printed (70×70)"}
"""What CASOG's rows are called at a preset whose CASOG is not the paper's table setting (issue 30:
the cpu preset's CASOG is imitation plus a critic with TD3+BC's behaviour term, λ = 8)."""
VALID_RUNS = ("casog", "casog-no-alix")  # trained on 4/5 with the TD error of the other fifth tracked
VALID_FRACTION = 0.2


def method_label(algo: str, preset: str = "paper") -> str:
    """The table's label of ``algo`` trained at ``preset``: METHODS' label, with CASOG's name replaced
    where the preset's CASOG is another method (``PRESET_CASOG``): "CASOG + BC term (cpu)",
    "CASOG + BC term (cpu) w/o PER"..."""
    label = dict((a, lab) for lab, a in METHODS)[algo]
    name = PRESET_CASOG.get(preset)
    if name is None or not algo.startswith("casog"):
        return label
    return name if algo == "casog" else name + label[len("CASOG"):]


def _train_timed(algo: str, preset: str, data: Path, run: Path, seed: int, device: str,
                 overrides: dict | None = None, progress: bool = True) -> float:
    """Train (resuming an interrupted run); returns the total training wall time in hours."""
    from casog.train import make_config, train

    clock = run / "train_seconds.json"
    spent = json.loads(clock.read_text())["seconds"] if clock.exists() else 0.0
    if (run / "done").exists():
        return spent / 3600
    cfg = make_config(algo, preset, {"seed": seed, "device": device, **(overrides or {})})
    t0 = time.perf_counter()

    def save_clock(*_: object) -> None:
        # at every log line too, so a run killed mid-way keeps the time it had spent (atomic write)
        run.mkdir(parents=True, exist_ok=True)
        atomic_write_text(clock, json.dumps({"seconds": spent + time.perf_counter() - t0}))

    train(cfg, data, run, resume=(run / "checkpoint").exists(), progress=progress, callback=save_clock)
    save_clock()
    spent += time.perf_counter() - t0
    (run / "done").write_text("")
    return spent / 3600


def _save_result(path: Path, result: SeedResult, hours: float, selection: str = "greedy") -> None:
    report = EvalReport.of([result], training_hours=hours, selection=selection)
    atomic_write_text(path, report.to_json())


def _load_result(path: Path) -> tuple[SeedResult, float]:
    d = json.loads(path.read_text())
    if "per_seed" not in d:  # written before results were EvalReports: the SeedResult's fields + "hours"
        hours = d.pop("hours")
        d["deliveries"] = [SimDelivery(**x) for x in d["deliveries"]]
        return SeedResult(**d), hours
    report = EvalReport.from_dict(d)
    [result] = report.per_seed
    return result, float(report.training_hours or 0.0)


def _result_path(out: Path, algo: str, seed: int, selection: str) -> Path:
    return out / "results" / f"{algo}-s{seed}{selection_suffix(selection)}.json"


def _run_one(algo: str, seed: int, preset: str, data: Path, out: Path, n: int, device: str, selection: str,
             overrides: dict | None, progress: bool) -> None:
    """Train (or resume) one (method, seed), evaluate it and save its result file."""
    from casog.data import load_dataset

    run = out / "runs" / f"{algo}-s{seed}"
    h = _train_timed(algo, preset, data, run, seed, device, overrides, progress=progress)
    dev = "cpu" if device == "auto" else device
    [result] = evaluate_model(str(run), n=n, seeds=(seed,), device=dev, phantom=_phantom(load_dataset(data)),
                              selection=selection)
    _save_result(_result_path(out, algo, seed, selection), result, h, selection)


def _run_pending(pending: list[tuple[str, int]], jobs: int, *args) -> None:
    """Every pending (method, seed), in this process (``jobs`` = 1) or in ``jobs`` worker processes at
    once — several runs sharing one GPU; on a CPU they share its cores instead. Each result file is
    written when its run finishes, so an interruption loses only the runs in progress (they resume
    from their checkpoints)."""
    if jobs <= 1 or len(pending) <= 1:
        for algo, seed in pending:
            _run_one(algo, seed, *args)
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    *rest, _progress = args
    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(_run_one, algo, seed, *rest, False): (algo, seed) for algo, seed in pending}
        for fut in as_completed(futures):
            fut.result()  # re-raise a failed run's error here
            print(f"finished {futures[fut][0]} seed {futures[fut][1]}", flush=True)


def reproduce(preset: str, data: str | Path, out: str | Path, seeds: tuple[int, ...] = (0, 1, 2), n: int = 50,
              algos: tuple[str, ...] | None = None, device: str = "auto", figures: bool = True,
              progress: bool = True, selection: str = "greedy", jobs: int = 1,
              overrides: dict | None = None) -> list[TableRow]:
    """Train, evaluate and tabulate; returns the table rows (Human row included).

    ``selection`` (``casog.evaluate.SELECTIONS``): how the evaluation picks each action from π; the
    trained runs are shared, the results and tables are kept apart (``results/*-sampled.json``,
    ``table-sampled.md``; ``-controls`` for the per-control mode).
    ``jobs``: how many (method, seed) runs train at once, each in its own process. ``overrides``
    (``{"rl_steps": 1000, ...}``) apply to every run.
    """
    from casog.data import load_dataset

    data, out = Path(data), Path(out)
    (out / "results").mkdir(parents=True, exist_ok=True)
    dataset = load_dataset(data)
    methods = [(method_label(a, preset), a) for _, a in METHODS if algos is None or a in algos]
    pending = [(a, s) for _, a in methods for s in seeds if not _result_path(out, a, s, selection).exists()]
    _run_pending(pending, jobs, preset, data, out, n, device, selection, overrides, progress)
    rows: list[TableRow] = []
    for label, algo in methods:
        loaded = [_load_result(_result_path(out, algo, seed, selection)) for seed in seeds]
        rows.append(table_row(label, [r for r, _ in loaded], [h for _, h in loaded]))
    # the paper's order: CASOG and the baselines, then Human, then the ablations
    n_main = sum(a in MAIN_ALGOS for _, a in methods)
    rows.insert(n_main, human_row(dataset.episodes))
    stem = "table" + selection_suffix(selection)
    (out / f"{stem}.md").write_text(format_results(rows) + "\n")
    (out / f"{stem}.csv").write_text(results_csv(rows))
    if figures:
        for algo in VALID_RUNS:
            if algos is None or algo in algos:
                _train_timed(algo, preset, data, out / "runs" / f"{algo}-valid-s{seeds[0]}", seeds[0], device,
                             {**(overrides or {}), "valid_fraction": VALID_FRACTION}, progress=progress)
        make_figures(out, dataset, seeds[0], [a for _, a in methods], preset)
    from casog.train.curve import read_curve

    curves = [(label, _metrics(out / "runs" / f"{a}-s{s}")) for label, a in methods for s in seeds]
    if any(read_curve(m) for _, m in curves):  # cheap: drawn with --no-figures too
        learning_curve_figure(curves, out / "learning_curves.png")
    return rows


def _phantom(dataset):
    return next(iter(dataset.phantoms.values()))


def _metrics(run: Path) -> list[dict]:
    p = run / "metrics.jsonl"
    return [json.loads(ln) for ln in p.read_text().splitlines() if ln] if p.exists() else []


def learning_curve_figure(runs: list[tuple[str, list[dict]]], path: Path, selections: tuple[str, ...] | None = None,
                          title: str = "") -> None:
    """Success rate in the simulator against the training step: one panel per selection (greedy, the
    per-control mode...), one line per run from its "curve" lines (casog/train/curve.py), runs sharing
    a label (a method's seeds) sharing a colour; a dotted line at each run's end of imitation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from casog.evaluate import SELECTIONS
    from casog.train.curve import read_curve

    present = {r["selection"] for _, rows in runs for r in read_curve(rows)}
    selections = tuple(s for s in (selections or SELECTIONS) if s in present)
    if not selections:
        raise ValueError("no learning-curve lines in these runs (train with curve_every / --eval-every)")
    colours = {label: f"C{i}" for i, label in enumerate(dict.fromkeys(label for label, _ in runs))}
    fig, axes = plt.subplots(1, len(selections), figsize=(5.2 * len(selections), 3.8), squeeze=False, sharey=True)
    for ax, selection in zip(axes[0], selections, strict=True):
        seen = set()
        for label, rows in runs:
            pts = read_curve(rows, selection)
            if not pts:
                continue
            ax.plot([p["step"] for p in pts], [100 * p["success_rate"] for p in pts], marker=".", lw=1,
                    color=colours[label], alpha=0.85, label=None if label in seen else label)
            seen.add(label)
            ends = [p["step"] for p in pts if p["phase"] == "pretrain"]
            if ends and any(p["phase"] != "pretrain" for p in pts):
                ax.axvline(max(ends), color="grey", lw=0.6, ls=":")
        seeds = sorted({p["seed"] for _, rows in runs for p in read_curve(rows, selection)})
        n = sorted({p["n"] for _, rows in runs for p in read_curve(rows, selection)})
        ax.set_title(f"{selection}: success rate, {'/'.join(map(str, n))} deliveries, eval seed "
                     f"{', '.join(map(str, seeds))}", fontsize=9)
        ax.set_xlabel("training step (dotted: end of imitation)")
        ax.set_ylim(-3, 103)
        ax.legend(fontsize=7)
    axes[0][0].set_ylabel("success rate (%)")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def make_figures(out: Path, dataset, seed: int, algos: list[str], preset: str = "paper") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = {a: method_label(a, preset) for a in algos}
    # TD error over all transitions during training, per method
    fig, ax = plt.subplots(figsize=(6, 4))
    for algo in algos:
        ev = [m for m in _metrics(out / "runs" / f"{algo}-s{seed}") if m.get("kind") == "eval" and "td_train" in m]
        if ev:
            ax.plot([m["step"] for m in ev], [m["td_train"] for m in ev], label=labels[algo], marker=".")
    ax.set_xlabel("training step (pretraining + offline RL)")
    ax.set_ylabel("mean |TD error| over all transitions")
    ax.set_title("TD error during training")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "td_curves.png", dpi=120)
    plt.close(fig)

    # training vs validation TD error, with and without A-LIX
    fig, ax = plt.subplots(figsize=(6, 4))
    for algo, colour in zip(VALID_RUNS, ("tab:blue", "tab:orange"), strict=True):
        ev = [m for m in _metrics(out / "runs" / f"{algo}-valid-s{seed}") if m.get("kind") == "eval" and "td_valid" in m]
        if ev:
            steps = [m["step"] for m in ev]
            ax.plot(steps, [m["td_train"] for m in ev], color=colour, label=f"{labels[algo]}: training set")
            ax.plot(steps, [m["td_valid"] for m in ev], color=colour, ls="--", label=f"{labels[algo]}: validation set")
    ax.set_xlabel("training step")
    ax.set_ylabel("mean |TD error|")
    ax.set_title(f"TD error on the training set and the valid set (4:1 split, seed {seed})")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "td_train_valid.png", dpi=120)
    plt.close(fig)

    # mean TD error by tip position over the phantom (CASOG), and what A-LIX's S did
    run = out / "runs" / f"casog-s{seed}"
    if (run / "model.safetensors").exists():
        td_by_tip_figure(run, dataset, out / "td_by_tip.png")
        alix_figure(run, dataset, out / "alix_shift.png")
    diagnosis_figure(out, dataset, seed, algos, out / "diagnosis.png", preset=preset)


def td_by_tip_figure(run: Path, dataset, path: Path, cell: int = 4) -> np.ndarray:
    """Mean |TD error| of the dataset's transitions binned by tip position (``cell`` px squares)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from casog.data import Transitions
    from casog.train.td import td_errors

    t = Transitions.from_episodes(dataset.episodes, dataset.phantoms)
    td = td_errors(run, t, device="cpu")
    h, w = t.image_shape
    gh, gw = math.ceil(h / cell), math.ceil(w / cell)
    total, count = np.zeros((gh, gw)), np.zeros((gh, gw))
    gx = np.clip((t.tip[:, 0] // cell).astype(int), 0, gw - 1)
    gy = np.clip((t.tip[:, 1] // cell).astype(int), 0, gh - 1)
    np.add.at(total, (gy, gx), td)
    np.add.at(count, (gy, gx), 1)
    mean = np.where(count > 0, total / np.maximum(count, 1), np.nan)
    rl_steps = json.loads((run / "config.json").read_text()).get("rl_steps")
    fig, ax = plt.subplots(figsize=(5, 5))
    ax.imshow(_phantom(dataset).vessel_mask, cmap="gray_r", alpha=0.35, extent=(0, w, h, 0))
    im = ax.imshow(mean, cmap="inferno", extent=(0, gw * cell, gh * cell, 0), alpha=0.9)
    fig.colorbar(im, ax=ax, fraction=0.046, label="mean |TD error|")
    ax.set_title(f"TD error by distal tip position (CASOG after {rl_steps} RL steps)", fontsize=9)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return mean


def alix_figure(run: Path, dataset, path: Path, batch: int = 64) -> dict:
    """What A-LIX's learned shift range S does on binary masks: S and ND over training (from
    metrics.jsonl), and, for one batch through the trained model, the batch-mean gradient at the last
    A-LIX layer and each position's term log(1 + D/mean neighbour²) of ND. Returns the batch's ND and
    the fraction of positions whose gradient is exactly zero."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch
    from safetensors.torch import load_file

    from casog.data import Transitions
    from casog.nets import neighbour_offsets, normalized_discontinuity
    from casog.train.checkpoint import load_model_tensors
    from casog.train.config import TrainConfig
    from casog.train.data import DeviceData
    from casog.train.trainer import TARGET_FILE, build_algorithm

    tensors, d = load_model_tensors(run, torch.device("cpu"))
    cfg = TrainConfig.from_dict(d)
    algo = build_algorithm(cfg, torch.device("cpu"))
    algo.net.load_state_dict(tensors)
    algo.target.load_state_dict(load_file(str(run / TARGET_FILE)))
    alix = algo.net.alix
    captured: dict = {}
    measure = alix._capture_nd

    def capture(grad):
        captured["g"] = grad.detach().float()
        measure(grad)

    alix._capture_nd = capture
    t = Transitions.from_episodes(dataset.episodes, dataset.phantoms)
    data = DeviceData(t, torch.device("cpu"), algo.net.cfg)
    torch.manual_seed(0)
    algo.train_mode()
    _, total, _ = algo.compute(data.batch(torch.randint(len(data), (batch,))), "rl")
    total.backward()
    g = captured["g"].mean(0)  # (C, H, W): the batch-mean gradient ND scores
    gp = torch.nn.functional.pad(g[None], (1, 1, 1, 1), mode="replicate")[0]
    h, w = g.shape[1:]
    nb = torch.stack([gp[:, 1 + dh:1 + dh + h, 1 + dw:1 + dw + w] for dh, dw in neighbour_offsets()])
    term = torch.log1p((nb - g).square().mean(0) / (nb.square().mean(0) + 1e-20))  # (C, H, W)
    nd = float(normalized_discontinuity(captured["g"]))
    zero = float((g == 0).float().mean())

    metrics = [m for m in _metrics(run) if m.get("kind") == "train" and "nd" in m]
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    ax = axes[0]
    steps = [m["step"] for m in metrics]
    ax.plot(steps, [m["shift"] for m in metrics], color="tab:blue", label="S (pixels)")
    ax.axvline(cfg.pretrain_steps, color="grey", ls=":", lw=1)
    ax.set_xlabel("training step (S frozen in pretraining)")
    ax.set_ylabel("S (pixels)", color="tab:blue")
    ax2 = ax.twinx()
    ax2.plot(steps, [m["nd"] for m in metrics], color="tab:red", lw=0.8, label="ND")
    ax2.axhline(cfg.nd_target, color="tab:red", ls="--", lw=1)
    ax2.set_ylabel(f"ND (target {cfg.nd_target})", color="tab:red")
    ax.set_title("A-LIX: S and the ND of the last layer's gradient", fontsize=9)
    c = int(g.abs().flatten(1).mean(1).argmax())
    im = axes[1].imshow(g[c].abs().numpy(), cmap="magma")
    fig.colorbar(im, ax=axes[1], fraction=0.046)
    axes[1].set_title(f"|batch-mean ∇ẑ|, last A-LIX layer, channel {c}", fontsize=9)
    im = axes[2].imshow(term.mean(0).numpy(), cmap="viridis")
    fig.colorbar(im, ax=axes[2], fraction=0.046)
    axes[2].set_title(f"log(1 + D/mean nb²), mean over channels: ND = {nd:.3f}\n"
                      f"{100 * zero:.0f} % of (c, h, w) have a zero gradient (term 0)", fontsize=9)
    for a in axes[1:]:
        a.set_axis_off()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return {"nd": nd, "zero_fraction": zero}


def diagnosis_figure(out: Path, dataset, seed: int, algos: list[str], path: Path, radius: float = 6.0,
                     batch: int = 256, preset: str = "paper") -> dict[str, np.ndarray]:
    """Why a row came out as it did, from the runs of ``seed``: E[Q(o, a)], the policy's entropy and α
    over training (metrics.jsonl), and each method's greedy action distribution on the dataset's
    states whose tip lies within ``radius`` px of a bifurcation of the correct path, beside the
    volunteers' actions there. Returns {method: (10,) action frequencies} (and "Human")."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from casog.data import Transitions
    from casog.sim.actions import ACTION_NAMES, N_ACTIONS
    from casog.train.policy import load_policy

    labels = {a: method_label(a, preset) for _, a in METHODS}
    t = Transitions.from_episodes(dataset.episodes, dataset.phantoms)
    phantom = _phantom(dataset)
    near = np.flatnonzero(phantom.near_bifurcation(t.tip, radius))
    h, w = t.image_shape
    unpack = lambda rows: np.unpackbits(rows, axis=1)[:, : h * w].reshape(-1, h, w)  # noqa: E731
    vessel = unpack(t.vessels[t.phantom[near]])
    obs = np.stack([vessel, unpack(t.frames[t.frame[near]])], 1)
    prev = np.stack([vessel, unpack(t.frames[t.prev_frame[near]])], 1)
    freq = {"Human": np.bincount(t.action[near], minlength=N_ACTIONS) / max(len(near), 1)}
    for algo in algos:
        run = out / "runs" / f"{algo}-s{seed}"
        if not (run / "model.safetensors").exists():
            continue
        policy = load_policy(run)
        acts = np.concatenate([policy.act_batch(obs[i:i + batch], prev[i:i + batch], t.prev_action[near][i:i + batch])[0]
                               for i in range(0, len(near), batch)]) if len(near) else np.zeros(0, int)
        freq[labels[algo]] = np.bincount(acts, minlength=N_ACTIONS) / max(len(near), 1)

    colour = {labels[a]: f"C{i}" for i, (_, a) in enumerate(METHODS)} | {"Human": "black"}  # one per method
    fig, axes = plt.subplots(1, 4, figsize=(18, 4), gridspec_kw={"width_ratios": [1, 1, 1, 2.2]})
    for ax, key, title in ((axes[0], "q_data", "E[Q(o, a)] on the batch"),
                           (axes[1], "entropy", "policy entropy H[π(o)] (nats)"),
                           (axes[2], "alpha", "α (CASOG family)")):
        for algo in algos:
            m = [x for x in _metrics(out / "runs" / f"{algo}-s{seed}") if x.get("kind") == "train" and key in x]
            if m:
                ax.plot([x["step"] for x in m], [x[key] for x in m], label=labels[algo], lw=1, color=colour[labels[algo]])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("training step")
    for ax in axes[:3]:
        ax.legend(fontsize=6)
    ax = axes[3]
    width = 0.8 / max(len(freq), 1)
    for i, (name, f) in enumerate(freq.items()):
        ax.bar(np.arange(N_ACTIONS) + i * width, f, width, label=name, color=colour[name])
    ax.set_xticks(np.arange(N_ACTIONS) + 0.4 - width / 2, ACTION_NAMES[:N_ACTIONS], rotation=45, ha="right",
                  fontsize=7)
    ax.set_ylabel("fraction of states")
    ax.set_title(f"greedy actions at the {len(near)} dataset states within {radius:g} px of a bifurcation",
                 fontsize=9)
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return freq
