"""LeRobotDataset v3 and Minari: export, load with the real packages, import back unchanged."""

import dataclasses
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from casog.data.dataset import load_dataset, write_dataset
from casog.data.interchange import episode_stem, export_dataset, import_dataset, mask_to_png, png_to_mask

LEROBOT_PYTHON = Path(os.environ.get("CASOG_LEROBOT_PYTHON",
                                     Path(__file__).resolve().parents[2] / "lerobot-venv" / "bin" / "python"))
PYARROW = "pyarrow is in the optional extra: pip install -c constraints.txt -e '.[interchange]'"
MINARI = "minari is in the optional extra: pip install -c constraints.txt -e '.[interchange]'"


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    """Two volunteer deliveries on the default phantom; the second made a truncated one, so that both
    ways an episode ends travel."""
    from casog.demos.generate import volunteer_episodes
    from casog.demos.volunteers import VOLUNTEERS
    from casog.sim.phantom import Phantom

    root = tmp_path_factory.mktemp("ds")
    ph = Phantom.default()
    a, b = volunteer_episodes(0, ph, volunteers=VOLUNTEERS[:1], deliveries=2)
    b = dataclasses.replace(b, terminated=False, truncated=True, meta={**b.meta, "outcome": "truncated"})
    write_dataset(root, [a, b], [ph])
    return root


def assert_same_dataset(a, b) -> None:
    assert [p.name for p in a.paths] == [p.name for p in b.paths]
    assert len(a.episodes) == len(b.episodes) == 2
    for x, y in zip(a.episodes, b.episodes, strict=True):
        for f in ("wire", "actions", "rewards", "tip", "torque", "on_path"):
            u, v = getattr(x, f), getattr(y, f)
            assert u.dtype == v.dtype and u.shape == v.shape, f
            np.testing.assert_array_equal(u, v, err_msg=f)
        assert (x.terminated, x.truncated, x.meta) == (y.terminated, y.truncated, y.meta)
    assert a.phantoms.keys() == b.phantoms.keys()
    for pid, ph in a.phantoms.items():
        assert ph.to_json() == b.phantoms[pid].to_json()
        np.testing.assert_array_equal(ph.vessel_mask, b.phantoms[pid].vessel_mask)


def test_png_masks_are_lossless_and_checked_before_decoding():
    rng = np.random.default_rng(0)
    m = rng.random((7, 9)) < 0.3
    np.testing.assert_array_equal(png_to_mask(mask_to_png(m), (7, 9), "m"), m)
    with pytest.raises(ValueError, match="image is 7x9, expected 9x7"):
        png_to_mask(mask_to_png(m), (9, 7), "m")
    with pytest.raises(ValueError, match="not a PNG"):
        png_to_mask(b"GIF89a" + bytes(30), (7, 9), "m")


def test_imported_names_cannot_leave_the_folder():
    assert episode_stem("V1_01", 3) == "V1_01"
    assert episode_stem("../../etc/passwd", 3) == "ep0003"
    assert episode_stem(".hidden", 4) == "ep0004"
    assert episode_stem(None, 5) == "ep0005"


# ---------------------------------------------------------------------------------------- LeRobot
def test_lerobot_round_trip(dataset_dir, tmp_path):
    pytest.importorskip("pyarrow", reason=PYARROW)
    export_dataset(dataset_dir, tmp_path / "lr", "lerobot")
    back = import_dataset(tmp_path / "lr", tmp_path / "back", "lerobot")
    assert_same_dataset(load_dataset(dataset_dir), back)


def test_lerobot_layout_rewards_and_final_observation(dataset_dir, tmp_path):
    pq = pytest.importorskip("pyarrow.parquet", reason=PYARROW)
    ds = load_dataset(dataset_dir)
    out = export_dataset(ds, tmp_path / "lr", "lerobot")
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2 and info["video_path"] is None
    assert info["total_episodes"] == 2 and info["total_frames"] == ds.n_steps
    assert info["features"]["observation.images.wire"] == {
        "dtype": "image", "shape": [140, 140, 1], "names": ["height", "width", "channels"]}
    assert not any(ft["dtype"] == "video" for ft in info["features"].values())

    data = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet").to_pylist()
    episodes = pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert len(data) == ds.n_steps
    for e, (ep, row) in enumerate(zip(ds.episodes, episodes, strict=True)):
        frames = data[row["dataset_from_index"]:row["dataset_to_index"]]
        assert row["length"] == len(frames) == ep.length and {f["episode_index"] for f in frames} == {e}
        # row t holds (o_t, a_t, r_t): the reward is the one of the action in the same row
        np.testing.assert_array_equal([f["action"] for f in frames], ep.actions)
        np.testing.assert_array_equal(np.float32([f["next.reward"] for f in frames]), ep.rewards)
        assert [f["next.done"] for f in frames] == [False] * (ep.length - 1) + [ep.terminated]
        assert [f["next.truncated"] for f in frames] == [False] * (ep.length - 1) + [ep.truncated]
        np.testing.assert_array_equal(png_to_mask(frames[3]["observation.images.wire"]["bytes"], (140, 140), "w"),
                                      ep.wire[3])
        # o_T has no row; it is in the episode's metadata row
        np.testing.assert_array_equal(png_to_mask(row["final/observation.images.wire"], (140, 140), "w"), ep.wire[-1])
        np.testing.assert_array_equal(np.float32(row["final/observation.state"][:2]), ep.tip[-1])
        assert json.loads(row["casog/meta"]) == ep.meta
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert np.allclose(stats["next.reward"]["mean"], [np.concatenate([e.rewards for e in ds.episodes]).mean()])
    assert np.asarray(stats["observation.images.wire"]["mean"]).shape == (1, 1, 1)
    tasks = pq.read_table(out / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert "reward of `action` at row `t`" in (out / "README.md").read_text()


def test_lerobot_export_replaces_only_an_earlier_export(dataset_dir, tmp_path):
    pytest.importorskip("pyarrow", reason=PYARROW)
    ds = load_dataset(dataset_dir)
    out = export_dataset(ds, tmp_path / "lr", "lerobot")
    with pytest.raises(FileExistsError, match="not empty"):
        export_dataset(ds, out, "lerobot")
    export_dataset(ds, out, "lerobot", overwrite=True)
    other = tmp_path / "notes"
    other.mkdir()
    (other / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        export_dataset(ds, other, "lerobot", overwrite=True)
    assert (other / "keep.txt").read_text() == "mine"


LEROBOT_CHECK = textwrap.dedent('''
    import sys
    import numpy as np
    import datasets
    import pyarrow.parquet as pq
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.datasets.utils import get_hf_features_from_features

    root, expected = sys.argv[1], np.load(sys.argv[2])
    ds = LeRobotDataset("casog/test", root=root)
    n = len(expected["action"])
    assert ds.num_episodes == 2 and len(ds) == n, (ds.num_episodes, len(ds))
    items = [ds[i] for i in range(n)]
    wire = np.stack([it["observation.images.wire"].numpy() for it in items])  # (N, 1, H, W) in [0, 1]
    assert wire.shape == (n, 1, 140, 140), wire.shape
    assert np.array_equal(wire[:, 0] > 0.5, expected["wire"]) and set(np.unique(wire)) <= {0.0, 1.0}
    for key in ("action", "next.reward", "next.done", "episode_index", "frame_index"):
        got = np.stack([it[key].numpy() for it in items]).reshape(n)
        assert np.array_equal(got, expected[key]), key
    state = np.stack([it["observation.state"].numpy() for it in items])
    assert np.array_equal(state, expected["state"])
    assert items[0]["task"].startswith("deliver the guidewire"), items[0]["task"]
    schema = pq.read_schema(f"{root}/data/chunk-000/file-000.parquet")
    assert datasets.Features.from_arrow_schema(schema) == get_hf_features_from_features(ds.meta.features)
    assert ds.meta.stats["observation.state"]["mean"].shape == (4,)
    # history windows use the per-episode index ranges: the first frame of episode 1 pads its past
    past = LeRobotDataset("casog/test", root=root, delta_timestamps={"action": [-0.5, 0.0]})
    first = int(ds.meta.episodes[1]["dataset_from_index"])
    assert past[first]["action_is_pad"].tolist() == [True, False]
    print("lerobot", __import__("lerobot").__version__, "OK")
''')


TORCHVISION_STANDIN = textwrap.dedent('''
    """Stand-in for torchvision's transforms.ToTensor only (see tests/test_interchange.py)."""
    import sys, types
    import numpy as np
    import torch

    __version__ = "0.0-standin"


    class ToTensor:
        def __call__(self, pic):
            a = np.array(pic)
            a = a[:, :, None] if a.ndim == 2 else a
            t = torch.from_numpy(np.ascontiguousarray(a.transpose(2, 0, 1)))
            return t.float().div(255) if t.dtype == torch.uint8 else t.float()


    transforms = types.ModuleType("torchvision.transforms")
    transforms.ToTensor = ToTensor
    sys.modules["torchvision.transforms"] = transforms
''')


def test_lerobot_loads_with_lerobot(dataset_dir, tmp_path):
    pytest.importorskip("pyarrow", reason=PYARROW)
    why = "lerobot pins torch<2.11, ours is 2.13: create its venv as docs/interchange.md says, or set CASOG_LEROBOT_PYTHON"
    if not LEROBOT_PYTHON.exists():
        pytest.skip(f"no LeRobot environment at {LEROBOT_PYTHON} ({why})")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp_path / "hf-cache")}
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import torchvision"], capture_output=True, timeout=600)
    if probe.returncode != 0:
        # PyPI's torchvision for torch 2.13 is a CUDA build that cannot load beside the CPU torch; on a
        # dataset without videos LeRobot uses torchvision for one thing, transforms.ToTensor (PIL → CHW
        # float in [0, 1]), so a stand-in with exactly that goes first on the path (docs/interchange.md)
        stub = tmp_path / "stub" / "torchvision"
        stub.mkdir(parents=True)
        (stub / "__init__.py").write_text(TORCHVISION_STANDIN)
        env["PYTHONPATH"] = str(stub.parent)
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import lerobot.datasets.lerobot_dataset"],
                           capture_output=True, text=True, env=env, timeout=600)
    if probe.returncode != 0:
        pytest.skip(f"{LEROBOT_PYTHON} cannot import lerobot ({why}): {probe.stderr.strip().splitlines()[-1:]}")
    ds = load_dataset(dataset_dir)
    out = export_dataset(ds, tmp_path / "lr", "lerobot")
    eps = ds.episodes
    last = [np.arange(e.length) == e.length - 1 for e in eps]
    np.savez(tmp_path / "expected.npz",
             wire=np.concatenate([e.wire[:-1] for e in eps]),
             action=np.concatenate([e.actions for e in eps]),
             **{"next.reward": np.concatenate([e.rewards for e in eps]),
                "next.done": np.concatenate([m & e.terminated for m, e in zip(last, eps, strict=True)]),
                "episode_index": np.concatenate([np.full(e.length, i) for i, e in enumerate(eps)]),
                "frame_index": np.concatenate([np.arange(e.length) for e in eps])},
             state=np.concatenate([np.column_stack([e.tip, e.torque, e.on_path])[:-1] for e in eps]).astype(np.float32))
    (tmp_path / "check.py").write_text(LEROBOT_CHECK)
    r = subprocess.run([str(LEROBOT_PYTHON), str(tmp_path / "check.py"), str(out), str(tmp_path / "expected.npz")],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "OK" in r.stdout


# ---------------------------------------------------------------------------------------- Minari
def test_minari_loads_recovers_the_env_and_round_trips(dataset_dir, tmp_path, monkeypatch):
    minari = pytest.importorskip("minari", reason=MINARI)
    from casog.sim import ENV_ID
    from casog.sim.env import GuidewireDeliveryEnv

    ds = load_dataset(dataset_dir)
    path = export_dataset(ds, tmp_path / "root", "minari", dataset_id="casog/guidewire/test-v0")
    assert path == (tmp_path / "root" / "casog/guidewire/test-v0").absolute()

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "root"))
    m = minari.load_dataset("casog/guidewire/test-v0")
    assert m.total_episodes == 2 and m.total_steps == ds.n_steps
    for e, ep in zip(m.iterate_episodes(), ds.episodes, strict=True):
        assert e.observations.shape == (ep.length + 1, 2, 140, 140) and e.observations.dtype == np.uint8
        np.testing.assert_array_equal(e.observations[:, 1], ep.wire)  # every o_t, o_T included, exactly
        np.testing.assert_array_equal(e.rewards, ep.rewards)  # rewards[t] is the reward of actions[t]
        np.testing.assert_array_equal(e.actions, ep.actions)
        assert e.terminations[-1] == ep.terminated and e.truncations[-1] == ep.truncated
    env = m.recover_environment()
    assert env.spec.id == ENV_ID and isinstance(env.unwrapped, GuidewireDeliveryEnv)
    assert env.observation_space == m.observation_space
    obs, _ = env.reset(seed=0)
    assert m.observation_space.contains(obs)

    back = import_dataset(tmp_path / "root", tmp_path / "back", "minari")
    assert_same_dataset(ds, back)


# ---------------------------------------------------------------------------------------- CLI
@pytest.mark.parametrize("fmt", ["lerobot", "minari"])
def test_cli_export_then_import(fmt, dataset_dir, tmp_path):
    pytest.importorskip("pyarrow" if fmt == "lerobot" else "minari", reason=PYARROW if fmt == "lerobot" else MINARI)
    from casog.cli import app

    runner = CliRunner()
    r = runner.invoke(app, ["export", "--format", fmt, str(dataset_dir), str(tmp_path / "x")])
    assert r.exit_code == 0, r.output
    # it says what it wrote and where: the episodes, the steps, the folder (absolute) and its files
    n_steps = load_dataset(dataset_dir).n_steps
    where = tmp_path / "x" / ("casog/guidewire/demos-v0" if fmt == "minari" else "")
    files = [p for p in where.rglob("*") if p.is_file()]
    assert (f"wrote 2 episodes ({n_steps} steps) of {dataset_dir} as "
            f"{'a LeRobotDataset v3.0' if fmt == 'lerobot' else 'a Minari dataset'} to {where.resolve()} "
            f"({len(files)} files, ") in " ".join(r.output.split()), r.output
    r = runner.invoke(app, ["import", "--format", fmt, str(tmp_path / "x"), str(tmp_path / "back")])
    assert r.exit_code == 0, r.output
    assert "wrote 2 episodes" in r.output
    assert_same_dataset(load_dataset(dataset_dir), load_dataset(tmp_path / "back"))
    r = runner.invoke(app, ["import", "--format", fmt, str(tmp_path / "x"), str(tmp_path / "back")])
    assert r.exit_code == 1 and "already holds episodes" in r.output


def test_cli_refuses_an_unknown_format(dataset_dir, tmp_path):
    from casog.cli import app

    r = CliRunner().invoke(app, ["export", "--format", "rlds", str(dataset_dir), str(tmp_path / "x")])
    assert r.exit_code != 0 and "lerobot, minari" in r.output


if __name__ == "__main__":
    sys.exit(pytest.main([__file__]))


def test_lerobot_columns_are_what_their_declared_shapes_say(dataset_dir, tmp_path):
    """Read back, each frame column has the type its declaration in info.json means under LeRobot v3.0's
    rule (``lerobot.datasets.utils.get_hf_features_from_features``, which its loader casts the parquet
    to): shape (1,) is LeRobot's scalar — ``action``, ``next.reward``, ``frame_index``, … one number a
    row, a 0-d tensor from ``LeRobotDataset`` — and shape (k,) a list of k (``observation.state``). A
    length-1 list for ``action`` would fail that cast, so the declaration stays (1,) and its column a
    scalar (docs/interchange.md, "Shapes")."""
    pq = pytest.importorskip("pyarrow.parquet", reason=PYARROW)
    import pyarrow as pa

    out = export_dataset(load_dataset(dataset_dir), tmp_path / "lr", "lerobot")
    feats = json.loads((out / "meta" / "info.json").read_text())["features"]
    table = pq.read_table(out / "data" / "chunk-000" / "file-000.parquet")
    arrow = {"int64": pa.int64(), "float32": pa.float32(), "bool": pa.bool_()}
    for key, ft in feats.items():
        col = table.schema.field(key).type
        if ft["dtype"] == "image":
            assert pa.types.is_struct(col), key
        elif ft["shape"] == [1]:
            assert col == arrow[ft["dtype"]], (key, col)
            assert all(not isinstance(v, list) for v in table.column(key).to_pylist()), key
        else:
            assert (pa.types.is_list(col) or pa.types.is_fixed_size_list(col)) and col.value_type == arrow[ft["dtype"]]
            assert {len(v) for v in table.column(key).to_pylist()} == {ft["shape"][0]}, key
    assert feats["action"] == {"dtype": "int64", "shape": [1], "names": ["action_index"]}
    back = import_dataset(out, tmp_path / "back", "lerobot")  # ours reads it back as the episode's (T,) actions
    assert [e.actions.shape for e in back.episodes] == [(e.length,) for e in back.episodes]
