"""The training vocabulary the service offers — algorithms and presets — read from the library.

Nothing here lists a name: ``casog.train.config`` owns ``ALGOS``, ``PRESETS`` and the ablation switches,
and ``casog.algos`` the algorithm classes whose module docstrings describe them.
"""

from __future__ import annotations

import inspect
import re
from functools import cache

from backend.schemas.algorithms import AlgorithmCatalog, AlgorithmPublic, PresetPublic
from backend.schemas.jobs import JobCreate

_SENTENCE_END = re.compile(r"(?<! al)(?<! e\.g)(?<! i\.e)\.(?:\s|$)")  # "Kumar et al. 2020" goes on


def first_sentence(doc: str | None) -> str:
    """The first sentence of a docstring, on one line."""
    text = " ".join((doc or "").split()).replace("``", "")
    m = _SENTENCE_END.search(text)
    return text[: m.start() + 1] if m else text


def _description(algo: str) -> str:
    from casog.algos import ALGORITHMS
    from casog.train.config import TrainConfig, make_config

    family = TrainConfig(algo=algo).family
    text = first_sentence(inspect.getmodule(ALGORITHMS[family]).__doc__)
    if algo == family:
        return text
    # An ablation is its family's config with a few switches changed: name them, at the paper's preset.
    base, this = make_config(family, "paper").to_dict(), make_config(algo, "paper").to_dict()
    changed = [f"{k}={this[k]}" for k in this if k not in ("algo", "net") and this[k] != base[k]]
    changed += [f"net.{k}={v}" for k, v in this["net"].items() if v != base["net"][k]]
    return f"Ablation of {family}: {', '.join(changed)} (against {family}, at the paper preset)."


@cache
def catalog() -> AlgorithmCatalog:
    """Every algorithm (name, family, one-line description) and preset (its step budget and batch size)."""
    from casog.train.config import ALGOS, PRESETS, TrainConfig, make_config

    algorithms = [AlgorithmPublic(name=a, family=TrainConfig(algo=a).family, description=_description(a))
                  for a in ALGOS]
    presets = []
    for name, overrides in PRESETS.items():
        cfg = make_config("casog", name)
        presets.append(PresetPublic(name=name, pretrain_steps=cfg.pretrain_steps, rl_steps=cfg.rl_steps,
                                    batch_size=cfg.batch_size, overrides=dict(overrides)))
    fields = JobCreate.model_fields
    return AlgorithmCatalog(algorithms=algorithms, presets=presets, default_algorithm=fields["algorithm"].default,
                            default_preset=fields["preset"].default)
