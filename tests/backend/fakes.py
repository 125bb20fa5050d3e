"""Test doubles that are real code paths: episodes in the library's format, and a policy loader.

The fake policy reads its model folder's ``config.json``: ``{"fake": {"action": 2, "broken": "load" |
"infer", "sleep": 0.2}}``. Loaded with ``selection="sampled"`` (a sampled deployment) it draws its action from
its probabilities with its own generator (``seed``), as the library's ``Policy`` does; greedy and
``controls`` (the per-control mode) both give ``action`` (where 0.82 of π is).
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from pathlib import Path

import numpy as np

from casog.data.episode import Episode
from casog.sim.actions import N_ACTIONS, START_ACTION


def make_episode(actions: list[int], outcome: str = "success", operator: str = "volunteer-1",
                 phantom: str = "default", shape: tuple[int, int] = (140, 140), reward: float = 1.0,
                 seed: int = 0, **meta) -> Episode:
    rng = np.random.default_rng(seed)
    t = len(actions)
    h, w = shape
    wire = rng.random((t + 1, h, w)) < 0.01
    tip = np.stack([np.linspace(w / 2, w * 0.3, t + 1), np.linspace(h - 1, h * 0.2, t + 1)], axis=1).astype(np.float32)
    return Episode(wire=wire, actions=np.asarray(actions, dtype=np.int64),
                   rewards=np.full(t, reward, dtype=np.float32), tip=tip,
                   torque=np.linspace(0, 0.5, t + 1).astype(np.float32), on_path=np.ones(t + 1, dtype=bool),
                   terminated=outcome != "truncated", truncated=outcome == "truncated",
                   meta={"operator_id": operator, "phantom_id": phantom, "outcome": outcome, **meta})


def npz_bytes(ep: Episode, **replace: np.ndarray) -> bytes:
    """The episode's ``.npz`` bytes, with members replaced (to make malformed files)."""
    arrays = ep.to_arrays()
    arrays.update(replace)
    for k in [k for k, v in replace.items() if v is None]:
        del arrays[k]
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def spec_steps(n: int) -> dict:
    """A job's overrides that make its run spec ``n`` steps long (``TrainConfig.total_steps``: what the
    fake trainer runs and the worker's progress counts to)."""
    return {"pretrain_steps": n, "rl_steps": 0}


class FakePolicy:
    image_shape = (140, 140)
    """(H, W) it takes, as the library's ``Policy`` says."""

    def __init__(self, cfg: dict, selection: str = "greedy", seed: int | None = None):
        self.cfg = cfg
        self.calls = 0
        self.selection = selection
        self.rng = np.random.default_rng(seed)

    def act(self, obs: np.ndarray, prev_obs: np.ndarray, prev_action: int) -> tuple[int, np.ndarray]:
        assert obs.dtype == np.uint8 and obs.ndim == 3 and obs.shape[0] == 2, obs.shape
        assert prev_obs.shape == obs.shape and 0 <= prev_action <= START_ACTION
        self.calls += 1
        if self.cfg.get("broken") == "infer":
            raise RuntimeError("this model cannot infer")
        time.sleep(float(self.cfg.get("sleep", 0.0)))
        a = int(self.cfg.get("action", 0))
        probs = np.full(N_ACTIONS, 0.02)
        probs[a] = 1 - 0.02 * (N_ACTIONS - 1)
        return (int(self.rng.choice(N_ACTIONS, p=probs)) if self.selection == "sampled" else a), probs


def load_policy(model_dir: str | Path, selection: str = "greedy", seed: int | None = None) -> FakePolicy:
    cfg = json.loads((Path(model_dir) / "config.json").read_text()).get("fake", {})
    if cfg.get("broken") == "load":
        raise RuntimeError("this checkpoint is corrupt")
    return FakePolicy(cfg, selection, seed)


def upload(client, episodes: list[Episode], **meta):
    """POST one session of ``episodes`` (operator and phantom from the episodes unless given)."""
    files = [("files", (f"{e.meta.get('name', f'ep{i}')}.npz", npz_bytes(e), "application/octet-stream"))
             for i, e in enumerate(episodes)]
    r = client.post("/api/v1/sessions", data={"metadata": json.dumps(meta)}, files=files)
    assert r.status_code in (200, 201), r.text
    return r.json()


def npz_with_member(arrays: dict[str, np.ndarray], name: str, header: bytes, payload_bytes: int,
                    chunk_bytes: int = 1 << 20) -> bytes:
    """An episode's ``.npz`` (``arrays``) whose member ``name`` is replaced by ``header`` + ``payload_bytes``
    zeros, written in ``chunk_bytes`` pieces, so that the unpacked member is never held whole."""
    arrays = dict(arrays)
    del arrays[name]
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    with zipfile.ZipFile(buf, "a", zipfile.ZIP_DEFLATED) as zf, zf.open(f"{name}.npy", "w", force_zip64=True) as m:
        m.write(header)
        chunk = bytes(chunk_bytes)
        for start in range(0, payload_bytes, chunk_bytes):
            m.write(chunk[:min(chunk_bytes, payload_bytes - start)])
    return buf.getvalue()


def add_model(rt, name: str = "casog") -> int:
    """A registered model row with placeholder blobs (for tests that only need a model id), → its id."""
    from backend import models

    with rt.sessions() as db:
        row = models.Model(name=name, version=1, algorithm=name, checkpoint_blob="0" * 64, config_blob="1" * 64,
                           config={}, metrics={})
        db.add(row)
        db.commit()
        return row.id
