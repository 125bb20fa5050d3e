"""Pilot a configuration choice on a seed disjoint from the reported ones (docs/results: 1, 2, 3).

Trains one (method, preset, overrides) run at ``--seed`` and evaluates it with the paper's protocol
at the end of imitation pretraining and at the end of training, with each way of picking the action
(``casog.evaluate.SELECTIONS``: greedy, sampled, the per-control mode), on that same seed.
Prints one JSON line per evaluation and appends it to the run folder's evaluations.jsonl (beside
metrics.jsonl). Resumable (re-run the same command). Use it to choose hyperparameters, never on the reported seeds.

``--from RUN`` branches a variant of the offline-RL loop off another pilot's pretraining instead of
pretraining again; only options that act after pretraining may differ from that run's config
(``RL_ONLY``). Where pretraining's J(Q) steps follow imitation (``pretrain_critic="after"``) the run
also keeps ``before-rl/`` (the checkpoint at the first offline-RL step), and a branch that differs
only in what the offline-RL loop reads (``RL_LOOP_ONLY``) starts there: no critic steps again; one
that differs in J(Q) (``CRITIC_ONLY``) reruns the critic phase from the end of imitation.

    python bench/pilot.py --algo casog --preset cpu --seed 100 --set pretrain_encoder=imitation \\
        --data data/demos --out runs/pilot/imitation
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import typer

app = typer.Typer(add_completion=False)

# Config keys that change nothing before the first offline-RL step (so a branch may differ in them).
RL_ONLY = {"rl_encoder", "actor_imitation", "lr_actor", "lr_alpha", "lr_shift", "alpha_init",
           "target_entropy", "nd_target", "tensorboard", "log_every", "eval_every", "rl_steps",
           "rl_feature_cache", "threads"}  # threads: how many cores, not what is computed
# ... and of those, the keys that the "critic" phase (pretrain_critic="after") does not read either.
RL_LOOP_ONLY = RL_ONLY - {"rl_encoder", "rl_feature_cache"}
# Keys of J(Q) alone: with pretrain_critic="after" imitation does not read them, so a branch may differ
# in them and reruns the critic phase from the end of imitation.
CRITIC_ONLY = {"pessimism_value", "pessimism_sign", "beta"}


def _evaluate(model_dir: Path, seed: int, n: int, label: str, log: Path) -> None:
    """Evaluate with each selection; print each result as a JSON line and append it to ``log``."""
    from casog.evaluate import SELECTIONS, evaluate_model

    for selection in SELECTIONS:
        (r,) = evaluate_model(str(model_dir), n=n, seeds=(seed,), selection=selection)
        line = json.dumps({"at": label, "selection": selection, "n": n, "success": r.success_rate,
                           "reward_mean": round(r.reward_mean, 2)})
        print(line, flush=True)
        with log.open("a") as f:
            f.write(line + "\n")


@app.command()
def main(data: Path = typer.Option(..., help="dataset folder"),
         out: Path = typer.Option(..., help="run folder"),
         algo: str = typer.Option("casog"), preset: str = typer.Option("cpu"),
         seed: int = typer.Option(100, help="training and evaluation seed (not 1, 2 or 3)"),
         n: int = typer.Option(50, help="deliveries per evaluation"),
         set_: list[str] = typer.Option([], "--set", help="config override k=v (JSON value), repeatable"),
         from_: Path = typer.Option(None, "--from", help="branch off this pilot run's pretraining")) -> None:
    from casog.train import make_config, train

    if seed in (1, 2, 3):
        raise typer.BadParameter("seeds 1, 2, 3 are the reported ones; pilot on another", param_hint="--seed")
    overrides = {}
    for kv in set_:
        k, _, v = kv.partition("=")
        try:
            overrides[k] = json.loads(v)
        except json.JSONDecodeError:
            overrides[k] = v
    cfg = make_config(algo, preset, {"seed": seed, **overrides})
    resume = (out / "checkpoint").exists()
    pre, before_rl = out / "after-pretraining", out / "before-rl"
    if from_ is not None and not pre.exists():
        _branch(from_, out, cfg)
        resume = True
    if cfg.pretrain_steps and cfg.family != "bc" and not pre.exists():
        train(cfg, data, out, resume=resume, stop_at=cfg.pretrain_steps)
        _snapshot(out, pre)
        resume = True
    if pre.exists() and from_ is None:  # a branch's pretraining is its --from run's: evaluated there
        _evaluate(pre, seed, n, f"step {cfg.pretrain_steps} (end of pretraining)", out / "evaluations.jsonl")
    if cfg.critic_steps and not before_rl.exists():
        train(cfg, data, out, resume=resume, stop_at=cfg.pretrain_steps + cfg.critic_steps)
        _snapshot(out, before_rl)
    train(cfg, data, out, resume=resume)
    _evaluate(out, seed, n, f"step {cfg.total_steps} (end)", out / "evaluations.jsonl")


def _snapshot(out: Path, dest: Path) -> None:
    """Copy the run's config, model and checkpoint to ``dest``, whole or not at all."""
    tmp = dest.with_name(dest.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    for f in ("config.json", "model.safetensors"):
        shutil.copy2(out / f, tmp / f)
    shutil.copytree(out / "checkpoint", tmp / "checkpoint")  # for --from branches
    tmp.replace(dest)


def _branch(run: Path, out: Path, cfg) -> None:
    """Start ``out`` from pilot ``run``'s pretraining with ``cfg``'s offline-RL options: at its
    ``before-rl`` checkpoint where the differences allow, else at its ``after-pretraining`` one."""
    from casog.train.trainer import load_saved_config

    src, pre = run / "after-pretraining", out / "after-pretraining"
    if not (src / "checkpoint").exists():
        raise typer.BadParameter(f"{src}/checkpoint missing: pretrain that pilot first", param_hint="--from")
    saved = json.loads((src / "config.json").read_text())
    theirs = dict(saved)
    theirs.pop("format", None)
    ours = json.loads(json.dumps(cfg.to_dict()))  # tuples as JSON lists, like the saved config
    ours["net"]["image_shape"] = theirs["net"]["image_shape"]
    for k in ("precision",):  # resolved when training starts (bf16 / channels_last land in net)
        ours[k] = theirs[k]
    ours["net"].update({k: theirs["net"][k] for k in ("bf16", "channels_last")})
    # A-LIX layers that were identities in pretraining (alix_pretrain=False) hold only S: a branch may
    # drop them (net.alix=false), and with them S from the checkpoint.
    drop_alix = not ours["net"]["alix"] and theirs["net"]["alix"] and not theirs["alix_pretrain"]
    if drop_alix:
        ours["net"]["alix"], ours["alix_pretrain"] = True, False
    changed = {k for k in ours if ours[k] != theirs.get(k)}
    differ = changed - RL_ONLY - (CRITIC_ONLY if cfg.critic_steps else set())
    if drop_alix:
        ours["net"]["alix"] = False
    if differ:
        raise typer.BadParameter(f"differs from {src} before offline RL: {sorted(differ)}", param_hint="--from")
    start = run / "before-rl"
    if not ((start / "checkpoint").exists() and cfg.critic_steps and not drop_alix and changed <= RL_LOOP_ONLY):
        start = src
    out.mkdir(parents=True, exist_ok=True)
    shutil.copytree(src, out / "after-pretraining.tmp", dirs_exist_ok=True)
    shutil.copytree(start / "checkpoint", out / "checkpoint", dirs_exist_ok=True)
    if start != src:
        shutil.copytree(start, out / "before-rl", dirs_exist_ok=True)
    if drop_alix:
        from safetensors.torch import load_file, save_file

        state = out / "checkpoint" / "state.safetensors"
        save_file({k: v for k, v in load_file(str(state)).items() if "shift_param" not in k}, str(state))
    (out / "config.json").write_text(json.dumps({"format": saved["format"], **ours}, indent=2))
    assert load_saved_config(out) is not None
    (out / "after-pretraining.tmp").replace(pre)


if __name__ == "__main__":
    app()
