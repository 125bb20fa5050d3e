"""The training vocabulary the service offers — algorithms and presets — read from the library.

Nothing here lists a name: ``casog.train.config`` owns ``ALGOS``, ``PRESETS`` and the ablation switches,
and ``casog.algos`` the algorithm classes whose module docstrings describe them.

The catalog is a constant of the installed library: built once per process (:func:`catalog`, warmed at
start-up) and served as the same bytes (:func:`catalog_json`). It reads each family's docstring from its
module's source (``casog.algos.<family>``, :func:`family_doc`) instead of importing ``casog.algos``: that
import pulls in torch, which took ~9 s on a cold start and 18 s under the fuzzer's load, the first time
``GET /algorithms`` was asked.
"""

from __future__ import annotations

import ast
import re
from functools import cache
from pathlib import Path

from backend.schemas.algorithms import AlgorithmCatalog, AlgorithmPublic, PresetPublic
from backend.schemas.jobs import JobCreate

_SENTENCE_END = re.compile(r"(?<! al)(?<! e\.g)(?<! i\.e)\.(?:\s|$)")  # "Kumar et al. 2020" goes on


def first_sentence(doc: str | None) -> str:
    """The first sentence of a docstring, on one line."""
    text = " ".join((doc or "").split()).replace("``", "")
    m = _SENTENCE_END.search(text)
    return text[: m.start() + 1] if m else text


def family_doc(family: str) -> str | None:
    """The docstring of ``casog.algos.<family>`` (where ``casog.algos.ALGORITHMS[family]`` is defined —
    tests/backend/test_algorithms.py pins that), read from its source without importing it."""
    import casog  # already imported (casog.train.config); find_spec("casog.algos.x") would import casog.algos

    for root in casog.__path__:
        source = Path(root) / "algos" / f"{family}.py"
        if source.is_file():
            return ast.get_docstring(ast.parse(source.read_text(encoding="utf-8")))
    return None


def _description(algo: str) -> str:
    from casog.train.config import TrainConfig, make_config

    family = TrainConfig(algo=algo).family
    text = first_sentence(family_doc(family))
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


@cache
def catalog_json() -> bytes:
    """:func:`catalog` serialised once: what ``GET /algorithms`` answers, byte for byte."""
    return catalog().model_dump_json().encode()
