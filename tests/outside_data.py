"""Datasets that casog did not write, for the import tests: Minari datasets recorded by minari's own
``DataCollector`` around the simulator, and LeRobot v3 folders (the layout LeRobot's docs and writer
give, written here with pyarrow; ``tests/test_outside_datasets.py`` also runs LeRobot's own writer where
its environment exists)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

MAX_STEPS = 12


def rollouts(n: int, seed: int = 0, steps: int = MAX_STEPS, frames: bool = False) -> list[dict]:
    """``n`` short random deliveries on the default phantom: per episode the observations (T+1, 2, H, W),
    actions, rewards, tips, torques, flags, and (``frames``) the camera frames the env renders."""
    from casog.sim import GuidewireDeliveryEnv

    env = GuidewireDeliveryEnv()
    rng = np.random.default_rng(seed)
    out = []
    for e in range(n):
        o, info = env.reset(seed=seed + e)
        ep = {"obs": [o], "tip": [info["tip"]], "torque": [info["torque"]], "actions": [], "rewards": [],
              "rgb": [env.render_frame()] if frames else [], "terminated": False, "truncated": False}
        for _ in range(steps):
            a = int(rng.integers(0, 10))
            o, r, te, tr, info = env.step(a)
            ep["actions"].append(a)
            ep["rewards"].append(r)
            ep["obs"].append(o)
            ep["tip"].append(info["tip"])
            ep["torque"].append(info["torque"])
            if frames:
                ep["rgb"].append(env.render_frame())
            if te or tr:
                ep["terminated"], ep["truncated"] = te, tr
                break
        out.append({k: np.asarray(v) if isinstance(v, list) else v for k, v in ep.items()})
    return out


def collect_minari(root: Path, dataset_id: str, n: int, seed: int = 0, camera: bool = False, **collector) -> Path:
    """Record ``n`` random deliveries with minari's ``DataCollector`` around ``casog/GuidewireDelivery-v0``
    (``camera``: wrapped so that the observation is the rendered RGB frame, as a lab's camera gives).
    The step info is cut to tip and torque (the env's full info holds objects minari cannot store).
    Returns the datasets root; the true episodes are in ``rollouts(n, seed)``."""
    import gymnasium as gym
    from minari import DataCollector

    import casog.sim  # noqa: F401  (registers the env)

    class Camera(gym.Wrapper):
        def __init__(self, env):
            super().__init__(env)
            if camera:
                h, w = env.unwrapped.phantom.shape
                self.observation_space = gym.spaces.Box(0, 255, (h, w, 3), np.uint8)

        def _out(self, o, info):
            o = self.env.unwrapped.render_frame() if camera else o
            return o, {"tip": np.asarray(info["tip"], np.float32), "torque": np.float32(info["torque"])}

        def reset(self, **kw):
            return self._out(*self.env.reset(**kw))

        def step(self, a):
            o, r, te, tr, info = self.env.step(a)
            o, info = self._out(o, info)
            return o, r, te, tr, info

    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        env = DataCollector(Camera(gym.make("casog/GuidewireDelivery-v0")), record_infos=True, **collector)
        rng = np.random.default_rng(seed)
        for e in range(n):
            env.reset(seed=seed + e)
            for _ in range(MAX_STEPS):
                _, _, te, tr, _ = env.step(int(rng.integers(0, 10)))
                if te or tr:
                    break
        env.create_dataset(dataset_id=dataset_id, algorithm_name="random actions", author="another lab")
        env.close()
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old
    return root


def png(a: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".png", a[..., ::-1] if a.ndim == 3 else a)  # cv2 writes BGR
    assert ok
    return buf.tobytes()


def write_lerobot_v3(out: Path, eps: list[dict], action_dtype: str = "int64", video: bool = False) -> Path:
    """A LeRobotDataset v3.0 folder as LeRobot's writer lays it out (meta/info.json, meta/tasks.parquet,
    meta/episodes/chunk-000/file-000.parquet, data/chunk-000/file-000.parquet; images embedded as
    PNG in the parquet rows, three channels as LeRobot's image writer requires): a top camera frame,
    the wire mask as a gray image, ``observation.state`` = (tip x, tip y, torque), ``action``,
    ``next.reward``, ``next.done``. One row per observation but the last (LeRobot keeps no o_T)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from casog.data.interchange.lerobot import DEFAULT_FEATURES, _frame_table, _tasks_table

    h, w = eps[0]["obs"].shape[2:]
    img = {"dtype": "video" if video else "image", "shape": [h, w, 3], "names": ["height", "width", "channels"]}
    feats = {"observation.images.top": img, "observation.images.wire": dict(img, dtype="image"),
             "observation.state": {"dtype": "float32", "shape": [3], "names": ["x", "y", "torque"]},
             "action": {"dtype": action_dtype, "shape": [1], "names": None},
             "next.reward": {"dtype": "float32", "shape": [1], "names": None},
             "next.done": {"dtype": "bool", "shape": [1], "names": None}, **DEFAULT_FEATURES}
    rows = {k: [] for k in feats}
    ep_rows, first = [], 0
    for e, ep in enumerate(eps):
        t = len(ep["actions"])
        for i in range(t):
            rows["observation.images.top"].append(png(ep["rgb"][i]))
            rows["observation.images.wire"].append(png(np.repeat(ep["obs"][i][1][..., None] * 255, 3, axis=2)))
            rows["observation.state"].append(np.array([*ep["tip"][i], ep["torque"][i]], np.float32))
            rows["action"].append(ep["actions"][i])
            rows["next.reward"].append(ep["rewards"][i])
            rows["next.done"].append(bool(ep["terminated"]) and i == t - 1)
            rows["timestamp"].append(i / 2)
            rows["frame_index"].append(i)
            rows["episode_index"].append(e)
            rows["index"].append(first + i)
            rows["task_index"].append(0)
        ep_rows.append({"episode_index": e, "tasks": ["deliver"], "length": t, "data/chunk_index": 0,
                        "data/file_index": 0, "dataset_from_index": first, "dataset_to_index": first + t})
        first += t
    data = out / "data" / "chunk-000" / "file-000.parquet"
    data.parent.mkdir(parents=True)
    stored = {k: dict(v, dtype="image") if v["dtype"] == "video" else v for k, v in feats.items()}
    pq.write_table(_frame_table(pa, rows, stored), data)
    (out / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), out / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    pq.write_table(_tasks_table(pa, ["deliver"]), out / "meta" / "tasks.parquet")
    info = {"codebase_version": "v3.0", "robot_type": "lab", "total_episodes": len(eps), "total_frames": first,
            "total_tasks": 1, "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200,
            "fps": 2, "splits": {"train": f"0:{len(eps)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": None, "features": feats}
    (out / "meta" / "info.json").write_text(json.dumps(info, indent=2))
    return out
