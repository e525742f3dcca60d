"""LeRobot v3.0 writer and v3.0 / v2.1 reader on small synthetic datasets with real video."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anchoralign.data.episodes import EpisodeSource
from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.check import check_dataset
from anchoralign.data.lerobot.reader import LeRobotSource
from anchoralign.testing.lerobot import write_synthetic_dataset, write_synthetic_v21
from anchoralign.data.lerobot.writer import LeRobotWriter

# CRF 20 (our default) on 32x32 synthetic frames: mean abs error ~3/255, mostly yuv420p chroma
# subsampling at the square's edges. A frame from the wrong timestamp is off by >> 10.
MAX_MEAN_ABS_ERR = 6.0


@pytest.fixture(scope="module")
def av1_ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("lr") / "av1"
    return root, write_synthetic_dataset(root, n_episodes=4, image_size=32, codec="av1", seed=1)


def _mae(a, b):
    return float(np.abs(a.astype(np.int32) - b.astype(np.int32)).mean())


def test_v3_layout_matches_lerobot(av1_ds):
    root, eps = av1_ds
    for rel in (L.INFO_PATH, L.STATS_PATH, L.TASKS_PATH, "meta/episodes/chunk-000/file-000.parquet",
                "data/chunk-000/file-000.parquet", "videos/observation.images.front/chunk-000/file-000.mp4",
                "videos/observation.images.wrist/chunk-000/file-000.mp4"):
        assert (root / rel).is_file(), rel
    info = json.loads((root / L.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 4 and info["total_frames"] == sum(len(e.actions) for e in eps)
    assert info["features"]["observation.images.front"]["info"]["video.codec"] == "av1"
    assert info["features"]["observation.images.front"]["info"]["video.g"] == 2
    assert info["features"]["action"]["shape"] == [7]
    data = pq.read_table(root / "data/chunk-000/file-000.parquet")
    assert data.schema.field("action").type == pa.list_(pa.float32(), 7)  # HF Sequence(float32, length=7)
    assert data.column("index").to_pylist() == list(range(info["total_frames"]))
    tasks = pq.read_table(root / L.TASKS_PATH)
    assert tasks.column_names == ["task", "task_index"]
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    ep = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert ep["length"] == [len(e.actions) for e in eps]
    cum = np.cumsum([0] + ep["length"]) / 20.0
    np.testing.assert_allclose(ep["videos/observation.images.front/from_timestamp"], cum[:-1])
    np.testing.assert_allclose(ep["videos/observation.images.front/to_timestamp"], cum[1:])
    assert ep["dataset_to_index"][-1] == info["total_frames"]


def test_v3_roundtrip_values_and_frames(av1_ds):
    root, eps = av1_ds
    src = LeRobotSource(root)
    assert isinstance(src, EpisodeSource)
    assert src.num_episodes == 4 and src.camera_names == ("front", "wrist") and src.fps == 20
    for e, ep in enumerate(eps):
        assert src.episode_length(e) == len(ep.actions)
        assert np.array_equal(src.actions(e), ep.actions)  # parquet values exactly
        assert np.array_equal(src.states(e), ep.states)
        assert src.instruction(e) == ep.task
        for cam in src.camera_names:
            frames = src.episode_frames(cam, e)
            gt = ep.images["observation.images." + cam]
            assert frames.shape == gt.shape  # frame count exact
            assert _mae(frames, gt) < MAX_MEAN_ABS_ERR
            # each decoded frame is the one for its timestamp, not a neighbour
            t = len(gt) // 2
            assert _mae(frames[t], gt[t]) < min(_mae(frames[t], gt[t - 1]), _mae(frames[t], gt[t + 1]))


def test_frame_seek_mode_matches_episode_cache(av1_ds):
    root, _ = av1_ds
    cached = LeRobotSource(root)
    seek = LeRobotSource(root, video_cache_mb=0)
    assert cached.cache_whole_episodes and not seek.cache_whole_episodes
    for ep, t in ((0, 0), (2, 5), (3, cached.episode_length(3) - 1)):
        a, b = cached.frame_images(ep, t), seek.frame_images(ep, t)
        for cam in a:
            assert np.array_equal(a[cam], b[cam])


def test_h264_roundtrip(tmp_path):
    eps = write_synthetic_dataset(tmp_path / "h264", n_episodes=2, image_size=32, codec="h264")
    src = LeRobotSource(tmp_path / "h264")
    assert json.loads((tmp_path / "h264" / L.INFO_PATH).read_text())["features"][
        "observation.images.wrist"]["info"]["video.codec"] == "h264"
    for e, ep in enumerate(eps):
        assert np.array_equal(src.actions(e), ep.actions)
        fr = src.episode_frames("wrist", e)
        assert fr.shape == ep.images["observation.images.wrist"].shape
        assert _mae(fr, ep.images["observation.images.wrist"]) < MAX_MEAN_ABS_ERR


def test_v21_reader(tmp_path):
    eps = write_synthetic_v21(tmp_path / "v21", n_episodes=3, image_size=32)
    src = LeRobotSource(tmp_path / "v21")
    assert src.version == "v2.1" and src.num_episodes == 3
    for e, ep in enumerate(eps):
        assert np.array_equal(src.actions(e), ep.actions)
        assert np.array_equal(src.states(e), ep.states)
        assert src.instruction(e) == ep.task
        fr = src.frame_images(e, 3)["front"]
        assert _mae(fr, ep.images["observation.images.front"][3]) < MAX_MEAN_ABS_ERR


def test_stats_json_matches_recomputation(av1_ds):
    root, eps = av1_ds
    stats = json.loads((root / L.STATS_PATH).read_text())
    acts = np.concatenate([e.actions for e in eps]).astype(np.float64)
    st = np.concatenate([e.states for e in eps]).astype(np.float64)
    for key, x in (("action", acts), ("observation.state", st)):
        assert set(stats[key]) == set(L.STAT_NAMES)
        np.testing.assert_allclose(stats[key]["mean"], x.mean(0), atol=1e-9)
        np.testing.assert_allclose(stats[key]["std"], x.std(0), atol=1e-9)
        np.testing.assert_allclose(stats[key]["q01"], np.quantile(x, 0.01, axis=0), atol=1e-9)
        np.testing.assert_allclose(stats[key]["q99"], np.quantile(x, 0.99, axis=0), atol=1e-9)
        assert stats[key]["count"] == [len(x)]
    assert np.asarray(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    rep = check_dataset(root)
    assert rep.ok, rep.problems
    assert all(rep.video_frames[k] == rep.expected_video_frames[k] for k in rep.video_frames)


def test_failed_write_leaves_no_dataset(tmp_path):
    target = tmp_path / "ds"
    eps = write_synthetic_dataset(tmp_path / "src", n_episodes=1, image_size=16)
    ep = eps[0]
    cams = {k: (16, 16) for k in ep.images}
    with pytest.raises(RuntimeError):
        with LeRobotWriter(target, cams) as w:
            w.add_episode(ep.task, ep.states, ep.actions, ep.images)
            raise RuntimeError("interrupted")
    assert not target.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["src"]  # temp dir cleaned up
    # an unfinished writer (a killed process) leaves only its hidden temp dir, never meta/info.json
    w = LeRobotWriter(target, cams)
    w.add_episode(ep.task, ep.states, ep.actions, ep.images)
    assert not (target / L.INFO_PATH).exists()
    w.abort()


def test_overwrite_replaces_atomically(tmp_path):
    root = tmp_path / "ds"
    write_synthetic_dataset(root, n_episodes=2, image_size=16, seed=0)
    with pytest.raises(FileExistsError, match="overwrite=true"):
        write_synthetic_dataset(root, n_episodes=1, image_size=16)
    eps = write_synthetic_dataset(root, n_episodes=1, image_size=16, seed=5, overwrite=True)
    src = LeRobotSource(root)
    assert src.num_episodes == 1 and np.array_equal(src.actions(0), eps[0].actions)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_writer_rejects_nan(tmp_path):
    ep = write_synthetic_dataset(tmp_path / "a", n_episodes=1, image_size=16)[0]
    bad = ep.actions.copy()
    bad[2, 1] = np.nan
    with LeRobotWriter(tmp_path / "b", {k: (16, 16) for k in ep.images}) as w:
        with pytest.raises(ValueError, match="NaN"):
            w.add_episode(ep.task, ep.states, bad, ep.images)
        w.add_episode(ep.task, ep.states, ep.actions, ep.images)
    assert LeRobotSource(tmp_path / "b").num_episodes == 1


def test_source_survives_fork_pickle(av1_ds):
    import pickle

    root, eps = av1_ds
    src = LeRobotSource(root)
    src.frame_images(0, 0)  # opens decoders in this process
    clone = pickle.loads(pickle.dumps(src))
    assert clone._containers == {}
    assert np.array_equal(clone.frame_images(1, 2)["front"], src.frame_images(1, 2)["front"])


_GC_AFTER_FORK = """
import gc, sys
import av
import torch
from torch.utils.data import DataLoader, Dataset
import anchoralign.data.lerobot.reader  # noqa: F401  (what any worker over our sources imports)

class Collects(Dataset):  # a worker whose first GC pass meets the parent's garbage
    def __len__(self):
        return 2
    def __getitem__(self, i):
        gc.collect()
        return torch.tensor(i)

gc.disable()  # the cycle stays uncollected in the parent until the fork (chance, in a busy process)
c = av.open(sys.argv[1])
frame = next(iter(c.decode(video=0)))
frame.to_ndarray(format="rgb24", threads=1)  # a reformatter: FFmpeg slice threads, in the parent only
cycle = [c]
cycle.append(cycle)
del c, frame, cycle  # unreachable: only the cyclic GC frees it, in whichever process runs it first
loader = DataLoader(Collects(), batch_size=1, num_workers=1, multiprocessing_context="fork")
print(sorted(int(b) for b in loader))
"""


@pytest.mark.subprocess
def test_a_forked_worker_never_frees_decoders_the_parent_left_as_garbage(av1_ds):
    """The full suite once hung here: a worker's GC freed an inherited container and joined FFmpeg
    threads that only the parent has. The worker must finish; without the fork hook it never does."""
    import os
    import signal
    import subprocess
    import sys

    root, _ = av1_ds
    video = root / "videos/observation.images.front/chunk-000/file-000.mp4"
    # its own session, so that a hung worker is killed with it rather than left behind
    p = subprocess.Popen([sys.executable, "-c", _GC_AFTER_FORK, str(video)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = p.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        pytest.fail("the DataLoader worker hung freeing a PyAV object it inherited through fork")
    assert p.returncode == 0, err[-2000:]
    assert out.strip() == "[0, 1]"


def test_image_dtype_features_in_parquet(tmp_path):
    """`image` features (PNG bytes in the data parquet, as HuggingFaceVLA/libero) decode losslessly."""
    import io
    import shutil

    from PIL import Image

    root = tmp_path / "img"
    eps = write_synthetic_dataset(root, n_episodes=3, image_size=32)
    key = "observation.images.front"
    png = []
    for ep in eps:
        for f in ep.images[key]:
            buf = io.BytesIO()
            Image.fromarray(f).save(buf, format="PNG")
            png.append({"bytes": buf.getvalue(), "path": None})
    p = root / "data/chunk-000/file-000.parquet"
    t = pq.read_table(p)
    t = t.append_column(key, pa.array(png, type=pa.struct([("bytes", pa.binary()), ("path", pa.string())])))
    pq.write_table(t, p, row_group_size=7)  # several row groups: exercises the row lookup
    info = json.loads((root / L.INFO_PATH).read_text())
    info["features"][key] = {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "channels"]}
    (root / L.INFO_PATH).write_text(json.dumps(info))
    shutil.rmtree(root / "videos" / key)
    src = LeRobotSource(root)
    for e, ep in enumerate(eps):
        assert np.array_equal(src.episode_frames("front", e), ep.images[key])  # PNG: exact
        assert _mae(src.frame_images(e, 4)["wrist"], ep.images["observation.images.wrist"][4]) < MAX_MEAN_ABS_ERR
