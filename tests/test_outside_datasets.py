"""Datasets casog did not write come in through a mapping: Minari datasets recorded by minari's own
``DataCollector`` (masks, and camera frames turned into masks by ``casog.sim.preprocess``), LeRobot v3
folders (LeRobot's layout; LeRobot's own writer where its environment exists). What cannot fit is
refused with a message that names the mapping key to set."""

import json
import os
import subprocess
import textwrap

import numpy as np
import pytest
from typer.testing import CliRunner

from casog.data.dataset import load_dataset
from casog.data.interchange import (
    DatasetFormatError,
    DatasetTooLarge,
    ReadLimits,
    import_dataset,
    read_dataset,
)
from casog.data.interchange.outside import MappingError, load_mapping
from casog.sim.preprocess import iou
from tests.outside_data import collect_minari, rollouts, write_lerobot_v3
from tests.test_interchange import LEROBOT_PYTHON, TORCHVISION_STANDIN

pytest.importorskip("pyarrow", reason="the interchange extra (pip install -c constraints.txt -e '.[interchange]')")
pytest.importorskip("minari", reason="the interchange extra (pip install -c constraints.txt -e '.[interchange]')")
JAX = "minari's DataCollector needs jax (minari[create]): pip install -c constraints.txt -e '.[dev]'"

MASKS = {"phantom": {"id": "default"}, "wire": {"key": "observations", "channel": 1},
         "vessel": {"key": "observations", "channel": 0}, "tip": "infos/tip", "torque": "infos/torque"}


@pytest.fixture(scope="module")
def truth():
    return rollouts(3, seed=5, frames=True)


@pytest.fixture(scope="module")
def minari_masks(tmp_path_factory):
    pytest.importorskip("jax", reason=JAX)
    return collect_minari(tmp_path_factory.mktemp("mm"), "lab/guidewire/masks-v0", 3, seed=5)


@pytest.fixture(scope="module")
def minari_camera(tmp_path_factory):
    pytest.importorskip("jax", reason=JAX)
    return collect_minari(tmp_path_factory.mktemp("mc"), "lab/guidewire/camera-v0", 3, seed=5, camera=True)


def test_a_datacollector_dataset_without_a_mapping_says_how_to_fit(minari_masks):
    with pytest.raises(DatasetFormatError, match="not a casog export.*needs a mapping .*--mapping") as e:
        read_dataset(minari_masks, "minari")
    assert e.value.field == "mapping"
    with pytest.raises(MappingError, match='phantom: missing: name the phantom.*"id"'):
        read_dataset(minari_masks, "minari", mapping={"wire": "observations"})
    with pytest.raises(MappingError, match="'observations' has 2 channels: say which one"):
        read_dataset(minari_masks, "minari", mapping={"phantom": "default", "wire": "observations"})


def test_a_datacollector_dataset_of_masks_comes_in_exactly(minari_masks, truth):
    ds = read_dataset(minari_masks, "minari", mapping=MASKS)
    assert len(ds.episodes) == 3 and list(ds.phantoms) == ["default"]
    for ep, want in zip(ds.episodes, truth, strict=True):
        np.testing.assert_array_equal(ep.wire, want["obs"][:, 1].astype(bool))
        np.testing.assert_array_equal(ep.actions, want["actions"])
        np.testing.assert_allclose(ep.rewards, want["rewards"])
        np.testing.assert_allclose(ep.tip, want["tip"])
        # DataCollector marks an episode that was reset before it ended as truncated
        assert (ep.terminated, ep.truncated) == (want["terminated"], not want["terminated"])
        assert ep.meta["phantom_id"] == "default" and ep.meta["rewards"] == "dataset"
    # the rewards recomputed from the tip track with the simulator's rule are the env's own
    computed = read_dataset(minari_masks, "minari", mapping={**MASKS, "reward": "tip"})
    for ep, want in zip(computed.episodes, truth, strict=True):
        np.testing.assert_allclose(ep.rewards, want["rewards"])
        assert ep.meta["rewards"] == "tip track"


def test_cli_imports_with_a_mapping_file(minari_masks, tmp_path, truth):
    from casog.cli import app

    (tmp_path / "map.json").write_text(json.dumps(MASKS))
    r = CliRunner().invoke(app, ["import", "--format", "minari", "--mapping", str(tmp_path / "map.json"),
                                 str(minari_masks), str(tmp_path / "out")])
    assert r.exit_code == 0, r.output
    back = load_dataset(tmp_path / "out")  # the episode loader's checks pass
    assert [e.length for e in back.episodes] == [len(t["actions"]) for t in truth]
    r = CliRunner().invoke(app, ["import", "--format", "minari", str(minari_masks), str(tmp_path / "out2")])
    assert r.exit_code == 1 and "--mapping" in r.output


def test_camera_frames_become_masks_by_the_preprocessing(minari_camera, truth):
    """The observation is the rendered RGB frame, JPEG-encoded by minari (its default for an image
    space): casog.sim.preprocess gives the wire; the tip is read off it when not mapped."""
    ds = read_dataset(minari_camera, "minari", mapping={"phantom": "default", "image": "observations",
                                                         "operator_id": "lab-b"})
    for ep, want in zip(ds.episodes, truth, strict=True):
        overlaps = [iou(a, b) for a, b in zip(ep.wire, want["obs"][:, 1].astype(bool), strict=True)]
        # JPEG smears a 1-2 px wire (mean IoU 0.69 here; PNG frames give > 0.8, see the LeRobot test)
        assert min(overlaps) > 0.4 and np.mean(overlaps) > 0.6, overlaps
        err = np.abs(ep.tip - want["tip"]).max(axis=1)  # px, read off the mask (a JPEG gap stops it early)
        assert np.median(err) < 2 and err.max() < 20, err
        np.testing.assert_array_equal(ep.actions, want["actions"])
        assert ep.meta["operator_id"] == "lab-b" and ep.meta["tip"] == "wire mask"


def test_minari_sizes_are_checked_before_decoding(minari_camera):
    mapping = {"phantom": "default", "image": "observations"}
    with pytest.raises(DatasetTooLarge, match="3 episodes, more than the limit of 2"):
        read_dataset(minari_camera, "minari", mapping=mapping, limits=ReadLimits(max_episodes=2))
    with pytest.raises(DatasetTooLarge, match="unpack to more") as e:  # 13 frames of 140x140x3 > 100 kB
        read_dataset(minari_camera, "minari", mapping=mapping, limits=ReadLimits(max_bytes=100_000))
    assert e.value.member.endswith("main_data.hdf5")


def test_minari_continuous_actions_are_refused(tmp_path):
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        obs = np.zeros((3, 2, 140, 140), np.uint8)
        minari.create_dataset_from_buffers(
            "lab/guidewire/float-v0", [EpisodeBuffer(id=0, observations=obs, actions=np.zeros((2, 2), np.float32),
                                                     rewards=np.zeros(2), terminations=np.zeros(2, bool),
                                                     truncations=np.array([False, True]))],
            observation_space=gym.spaces.Box(0, 1, (2, 140, 140), np.uint8),
            action_space=gym.spaces.Box(-1, 1, (2,), np.float32))
    finally:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    with pytest.raises(DatasetFormatError, match="action_space is Box float32.*continuous action cannot be mapped"):
        read_dataset(tmp_path, "minari", mapping={"phantom": "default", "wire": {"key": "observations", "channel": 1}})


def test_a_dict_observation_space_with_0_255_masks(tmp_path, truth):
    """Minari's Dict spaces are HDF5 groups: "observations/<key>" addresses one; a 0/255 uint8 mask (an
    image space, which minari JPEG-encodes unless told not to) is stored raw here, as a lab should."""
    import gymnasium as gym
    import minari
    from minari.data_collector import EpisodeBuffer

    space = gym.spaces.Dict({"wire": gym.spaces.Box(0, 255, (140, 140), np.uint8),
                             "camera_id": gym.spaces.Discrete(3)})
    bufs = [EpisodeBuffer(id=i, observations={"wire": ep["obs"][:, 1] * 255,
                                              "camera_id": np.zeros(len(ep["obs"]), np.int64)},
                          actions=ep["actions"], rewards=ep["rewards"],
                          terminations=np.arange(len(ep["actions"])) == -1,
                          truncations=np.arange(len(ep["actions"])) == len(ep["actions"]) - 1)
            for i, ep in enumerate(truth)]
    os.environ["MINARI_DATASETS_PATH"] = str(tmp_path)
    try:
        minari.create_dataset_from_buffers("lab/guidewire/dict-v0", bufs, observation_space=space,
                                           action_space=gym.spaces.Discrete(10), jpeg_encoding=False)
    finally:
        os.environ.pop("MINARI_DATASETS_PATH", None)
    ds = read_dataset(tmp_path, "minari", mapping={"phantom": "default", "wire": "observations/wire"})
    for ep, want in zip(ds.episodes, truth, strict=True):
        np.testing.assert_array_equal(ep.wire, want["obs"][:, 1].astype(bool))
        np.testing.assert_array_equal(ep.actions, want["actions"])
        assert ep.truncated and ep.meta["outcome"] == "truncated"
    with pytest.raises(MappingError, match="'observations/cam' is not a Box observation.*observations/wire"):
        read_dataset(tmp_path, "minari", mapping={"phantom": "default", "wire": "observations/cam"})


# ---------------------------------------------------------------------------------------- LeRobot
@pytest.fixture(scope="module")
def lerobot_dir(truth, tmp_path_factory):
    return write_lerobot_v3(tmp_path_factory.mktemp("lr") / "lab", truth)


LR_MASKS = {"phantom": "default", "wire": {"key": "observation.images.wire", "channel": 0},
            "tip": {"key": "observation.state", "index": [0, 1]}, "torque": {"key": "observation.state", "index": [2]}}


def test_lerobot_rows_become_episodes_the_last_row_is_o_T(lerobot_dir, truth):
    ds = read_dataset(lerobot_dir, "lerobot", mapping=LR_MASKS)
    for ep, want in zip(ds.episodes, truth, strict=True):
        t = len(want["actions"]) - 1  # T rows: T observations, T - 1 actions (the last row is o_T)
        assert ep.length == t
        np.testing.assert_array_equal(ep.wire, want["obs"][: t + 1, 1].astype(bool))
        np.testing.assert_array_equal(ep.actions, want["actions"][:t])
        np.testing.assert_allclose(ep.rewards, want["rewards"][:t])
        np.testing.assert_allclose(ep.tip, want["tip"][: t + 1])
    with pytest.raises(DatasetFormatError, match="features .* missing: not a casog export.*needs a mapping"):
        read_dataset(lerobot_dir, "lerobot")


def test_lerobot_camera_frames_and_an_action_table(lerobot_dir, truth):
    table = {str(i): ["backward", "forward"][i % 2] for i in range(10)}  # a coarse lab gamepad
    ds = read_dataset(lerobot_dir, "lerobot", mapping={"phantom": "default", "image": "observation.images.top",
                                                         "actions": table, "reward": 0.5})
    for ep, want in zip(ds.episodes, truth, strict=True):
        t = ep.length
        assert np.mean([iou(a, b) for a, b in zip(ep.wire, want["obs"][: t + 1, 1].astype(bool), strict=True)]) > 0.8
        np.testing.assert_array_equal(ep.actions, [0 if a % 2 else 5 for a in want["actions"][:t]])
        assert (ep.rewards == 0.5).all() and ep.meta["rewards"] == "constant"


def test_lerobot_refusals_name_the_key_and_the_fix(truth, tmp_path, lerobot_dir):
    floats = write_lerobot_v3(tmp_path / "f", truth[:1], action_dtype="float32")
    with pytest.raises(DatasetFormatError, match="'action' is float32.*continuous or non-integer") as e:
        read_dataset(floats, "lerobot", mapping=LR_MASKS)
    assert e.value.field == "mapping.action"
    video = write_lerobot_v3(tmp_path / "v", truth[:1], video=True)
    with pytest.raises(DatasetFormatError, match="video feature; videos are lossy.*use_videos=False"):
        read_dataset(video, "lerobot", mapping={"phantom": "default", "image": "observation.images.top"})
    with pytest.raises(MappingError, match="'observation.images.cam' is not a feature.*observation.images.top"):
        read_dataset(lerobot_dir, "lerobot", mapping={"phantom": "default", "wire": "observation.images.cam"})
    with pytest.raises(MappingError, match="no phantom 'lab-7' here: register it first, or give its vessel mask"):
        read_dataset(lerobot_dir, "lerobot", mapping={**LR_MASKS, "phantom": "lab-7"})
    with pytest.raises(MappingError, match="action values 0..9 are not casog's|not in the table"):
        read_dataset(lerobot_dir, "lerobot", mapping={**LR_MASKS, "actions": {"0": "forward"}})
    with pytest.raises(DatasetTooLarge, match="3 episodes, more than the limit of 1"):
        read_dataset(lerobot_dir, "lerobot", mapping=LR_MASKS, limits=ReadLimits(max_episodes=1))
    with pytest.raises(DatasetTooLarge, match="36 frames of 140x140x3 decoded.*more than the limit of 500000"):
        read_dataset(lerobot_dir, "lerobot", mapping=LR_MASKS, limits=ReadLimits(max_bytes=500_000))


def test_an_image_larger_than_declared_is_refused_from_its_header(truth, tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    from tests.outside_data import png

    folder = write_lerobot_v3(tmp_path / "lab", truth[:1])
    path = folder / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(path)
    images = table.column("observation.images.wire").to_pylist()
    images[3] = {"bytes": png(np.zeros((3000, 3000), np.uint8)), "path": None}  # 9 MB if decoded
    col = table.schema.get_field_index("observation.images.wire")
    pq.write_table(table.set_column(col, table.schema.field(col), pa.array(images, table.schema.field(col).type)), path)
    with pytest.raises(DatasetFormatError, match="episode 0: observation.images.wire 3: image is 3000x3000, declared "
                       "140x140") as e:
        read_dataset(folder, "lerobot", mapping=LR_MASKS)
    assert e.value.field == "mapping.wire"


def test_the_phantom_from_a_mask_image_in_the_dataset(truth, tmp_path):
    from casog.sim.phantom import Phantom
    from tests.outside_data import png

    folder = write_lerobot_v3(tmp_path / "lab", truth[:1])
    d = Phantom.default()
    (folder / "vessel.png").write_bytes(png(d.vessel_mask.astype(np.uint8) * 255))
    mapping = {**LR_MASKS, "phantom": {"mask": "vessel.png", "outset": [d.outset[0], d.outset[1] - 2], "target": list(d.target),
                                       "id": "lab-a"}}
    out = import_dataset(folder, tmp_path / "out", "lerobot", mapping=mapping)
    assert list(out.phantoms) == ["lab-a"] and out.episodes[0].meta["phantom_id"] == "lab-a"
    np.testing.assert_array_equal(out.phantoms["lab-a"].vessel_mask, d.vessel_mask)
    with pytest.raises(MappingError, match="must name a file inside the dataset folder"):
        read_dataset(folder, "lerobot", mapping={**mapping, "phantom": {**mapping["phantom"], "mask": "../x.png"}})


def test_mapping_files_are_checked_key_by_key():
    with pytest.raises(MappingError, match="colour: unknown key; the keys are wire, vessel, image"):
        load_mapping({"phantom": "default", "wire": "w", "colour": 1})
    with pytest.raises(MappingError, match="value 3 maps to 'sideways', not a casog action; casog's actions are"):
        load_mapping({"phantom": "default", "wire": "w", "actions": {"3": "sideways"}})
    with pytest.raises(MappingError, match='"outset" and "target"'):
        load_mapping({"phantom": {"mask": "v.png"}, "wire": "w"})
    with pytest.raises(MappingError, match="not JSON"):
        load_mapping(b"{nope")
    m = load_mapping(json.dumps({"phantom": "default", "image": "cam", "actions": ["forward", 5]}).encode())
    assert m.actions == {0: 0, 1: 5} and m.image.key == "cam" and m.phantom.id == "default"


# ---------------------------------------------------------------------------------------- LeRobot's writer
LEROBOT_WRITE = textwrap.dedent('''
    """Write a LeRobotDataset v3 with LeRobot's own writer (LeRobotDataset.create, add_frame, save_episode)."""
    import sys
    import numpy as np
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, src = sys.argv[1], np.load(sys.argv[2])
    h, w = src["wire0"].shape[1:3]
    img = {"dtype": "image", "shape": (h, w, 3), "names": ["height", "width", "channels"]}
    ds = LeRobotDataset.create("lab/guidewire", fps=2, root=out, use_videos=False, features={
        "observation.images.top": img, "observation.images.wire": dict(img),
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "torque"]},
        "action": {"dtype": "int64", "shape": (1,), "names": None},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None}})
    for e in range(int(src["n"])):
        t = len(src[f"act{e}"])
        for i in range(t):
            ds.add_frame({"observation.images.top": src[f"rgb{e}"][i],
                          "observation.images.wire": np.repeat(src[f"wire{e}"][i][..., None] * 255, 3, axis=2),
                          "observation.state": src[f"state{e}"][i], "action": src[f"act{e}"][i:i + 1],
                          "next.reward": src[f"rew{e}"][i:i + 1], "next.done": src[f"done{e}"][i:i + 1],
                          "task": "deliver the guidewire"})
        ds.save_episode()
    ds.finalize()
    print("written", ds.meta.total_episodes, "episodes")
''')


def test_a_dataset_written_by_lerobots_own_writer(truth, tmp_path):
    why = ("lerobot pins torch<2.11, ours is 2.13: create its venv as docs/interchange.md says, or set "
           "CASOG_LEROBOT_PYTHON")
    if not LEROBOT_PYTHON.exists():
        pytest.skip(f"no LeRobot environment at {LEROBOT_PYTHON} ({why})")
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(tmp_path / "hf-cache")}
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import torchvision"], capture_output=True, timeout=600)
    if probe.returncode != 0:  # as in tests/test_interchange.py: only transforms.ToTensor is used
        stub = tmp_path / "stub" / "torchvision"
        stub.mkdir(parents=True)
        (stub / "__init__.py").write_text(TORCHVISION_STANDIN)
        env["PYTHONPATH"] = str(stub.parent)
    arrays = {"n": len(truth)}
    for e, ep in enumerate(truth):
        t = len(ep["actions"])
        arrays.update({f"rgb{e}": ep["rgb"][:t], f"wire{e}": ep["obs"][:t, 1], f"act{e}": ep["actions"].astype(np.int64),
                       f"rew{e}": ep["rewards"].astype(np.float32),
                       f"state{e}": np.column_stack([ep["tip"], ep["torque"]])[:t].astype(np.float32),
                       f"done{e}": (np.arange(t) == t - 1) & bool(ep["terminated"])})
    np.savez(tmp_path / "src.npz", **arrays)
    (tmp_path / "write.py").write_text(LEROBOT_WRITE)
    r = subprocess.run([str(LEROBOT_PYTHON), str(tmp_path / "write.py"), str(tmp_path / "lr"), str(tmp_path / "src.npz")],
                       capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    ds = read_dataset(tmp_path / "lr", "lerobot", mapping=LR_MASKS)
    for ep, want in zip(ds.episodes, truth, strict=True):
        t = len(want["actions"]) - 1
        np.testing.assert_array_equal(ep.wire, want["obs"][: t + 1, 1].astype(bool))
        np.testing.assert_array_equal(ep.actions, want["actions"][:t])
        np.testing.assert_allclose(ep.rewards, want["rewards"][:t])
        np.testing.assert_allclose(ep.tip, want["tip"][: t + 1])
    camera = read_dataset(tmp_path / "lr", "lerobot", mapping={"phantom": "default", "image": "observation.images.top"})
    assert [e.length for e in camera.episodes] == [len(t["actions"]) - 1 for t in truth]
