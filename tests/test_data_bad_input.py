"""Malformed datasets and bad collect input fail early, naming the file and the field."""

import functools
import json
import shutil
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from anchoralign.data.collect import CollectConfigError, collect_demos, collect_vqa_corpus, run_collect
from anchoralign.data.datamodule import AnchorAlignDataModule
from anchoralign.data.episodes import DatasetFormatError
from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.reader import LeRobotSource
from anchoralign.testing.lerobot import synthetic_frames, write_synthetic_dataset

DATA = "data/chunk-000/file-000.parquet"
FRONT = "videos/observation.images.front/chunk-000/file-000.mp4"


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    root = tmp_path_factory.mktemp("bad") / "ok"
    write_synthetic_dataset(root, n_episodes=3, image_size=16, lengths=(8, 12))
    return root


@pytest.fixture
def ds(pristine, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(pristine, root)
    return root


def _setup_fails(root, **source_kw):
    """Through the DataModule, as training would: setup() must raise before any batch."""
    dm = AnchorAlignDataModule(root=root, source=functools.partial(LeRobotSource, **source_kw), num_workers=0,
                               val_num_workers=0)
    with pytest.raises(DatasetFormatError) as e:
        dm.setup("fit")
    return e.value


def test_missing_info_json(ds):
    (ds / L.INFO_PATH).unlink()
    err = _setup_fails(ds)
    assert "meta/info.json" in str(err) and str(ds) in str(err)


def test_unknown_codebase_version(ds):
    info = json.loads((ds / L.INFO_PATH).read_text())
    info["codebase_version"] = "v9.9"
    (ds / L.INFO_PATH).write_text(json.dumps(info))
    err = _setup_fails(ds)
    assert err.field == "codebase_version" and "v9.9" in str(err) and err.path.endswith("info.json")


def test_feature_missing_from_dataset(ds):
    err = _setup_fails(ds, cameras={"front": "observation.images.top"})
    assert err.field == "observation.images.top" and err.path.endswith("meta/info.json")
    assert "observation.images.front" in str(err)  # lists what the dataset has
    err = _setup_fails(ds, state_key="observation.joints")
    assert err.field == "observation.joints"


def test_action_dim_needs_explicit_mapping(tmp_path):
    eps = write_synthetic_dataset(tmp_path / "a8", n_episodes=2, image_size=16, action_dim=8)
    err = _setup_fails(tmp_path / "a8")
    assert err.field == "action" and "dimension is 8" in str(err) and "action_indices" in str(err)
    # an explicit mapping: drop dim 6 (say, a second gripper value)
    idx = [0, 1, 2, 3, 4, 5, 7]
    src = LeRobotSource(tmp_path / "a8", action_indices=idx)
    np.testing.assert_array_equal(src.actions(1), eps[1].actions[:, idx])
    with pytest.raises(DatasetFormatError, match="must be 7 indices"):
        LeRobotSource(tmp_path / "a8", action_indices=[0, 1, 2])


def test_truncated_parquet(ds):
    p = ds / DATA
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])
    err = _setup_fails(ds)
    assert err.path == str(p) and "truncated or corrupt" in str(err)
    assert "action" in err.field


def test_video_shorter_than_timestamps(ds):
    info = json.loads((ds / L.INFO_PATH).read_text())
    n = info["total_frames"]
    # re-encode the front camera with 3 frames missing at the end
    import av

    with av.open(str(ds / FRONT), "w") as c:
        s = c.add_stream("libx264", rate=20)
        s.width = s.height = 16
        s.pix_fmt = "yuv420p"
        for i, f in enumerate(synthetic_frames(n - 3, 16, 16, 0)):
            vf = av.VideoFrame.from_ndarray(f, format="rgb24")
            vf.pts = i
            for pk in s.encode(vf):
                c.mux(pk)
        for pk in s.encode():
            c.mux(pk)
    err = _setup_fails(ds)
    assert err.path == str(ds / FRONT) and err.field == "videos/observation.images.front/to_timestamp"
    assert "shorter than its timestamps" in str(err)
    # the lazy decode path says the same if header checks are skipped
    src = LeRobotSource(ds, validate_videos=False)
    with pytest.raises(DatasetFormatError, match="shorter than its timestamps"):
        src.frame_images(2, src.episode_length(2) - 1)


def test_nan_in_actions(ds):
    p = ds / DATA
    t = pq.read_table(p)
    a = np.stack(t.column("action").to_pylist()).astype(np.float32)
    ep = t.column("episode_index").to_numpy()
    fr = t.column("frame_index").to_numpy()
    row = int(np.flatnonzero((ep == 1) & (fr == 4))[0])
    a[row, 2] = np.nan
    col = pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), type=pa.list_(pa.float32(), 7))
    pq.write_table(t.set_column(t.schema.get_field_index("action"), "action", col), p)
    err = _setup_fails(ds)
    assert err.path == str(p) and err.field == "action"
    assert "episode 1, frame 4, dim 2" in str(err)


# ------------------------------------------------------------------ collect input


@pytest.fixture
def no_sim(monkeypatch):
    """Any attempt to build the simulator fails the test: checks must come first."""
    import anchoralign.sim.tabletop as tabletop

    def boom(*a, **k):
        raise AssertionError("the simulator was started before the input was checked")

    monkeypatch.setattr(tabletop, "TabletopEnv", boom)


@pytest.mark.parametrize("n", [0, -3, 2.5, True])
def test_non_positive_episode_count(no_sim, tmp_path, n):
    with pytest.raises(CollectConfigError, match="n_episodes must be a positive integer"):
        collect_demos(n_episodes=n, out=tmp_path / "x")


def test_unwritable_out(no_sim, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(CollectConfigError, match="not writable"):
        collect_demos(n_episodes=2, out=blocker / "ds")
    with pytest.raises(CollectConfigError, match="is a file"):
        collect_demos(n_episodes=2, out=blocker)


def test_existing_non_empty_out_needs_overwrite(no_sim, tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(CollectConfigError, match="overwrite=true"):
        collect_demos(n_episodes=2, out=out)
    with pytest.raises(CollectConfigError, match="overwrite=true"):
        collect_vqa_corpus(n_scenes=2, out=out)
    with pytest.raises(CollectConfigError, match="n_scenes"):
        collect_vqa_corpus(n_scenes=0, out=tmp_path / "v")


def test_unknown_keys_and_kind(no_sim, tmp_path):
    with pytest.raises(CollectConfigError, match="unknown collect option.*n_episode"):
        run_collect({"kind": "demos", "n_episode": 5})
    with pytest.raises(CollectConfigError, match="kind='video'"):
        run_collect({"kind": "video", "out": str(tmp_path)})


@pytest.mark.subprocess
def test_hydra_struct_mode_rejects_unknown_key(repo_root, tmp_path):
    r = subprocess.run([sys.executable, "collect.py", "n_episode=5", f"out={tmp_path / 'x'}"], cwd=repo_root,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert "n_episode" in r.stderr and "Could not override" in r.stderr
    assert not (tmp_path / "x").exists()
    r = subprocess.run([sys.executable, "collect.py", "n_episodes=0", f"out={tmp_path / 'y'}",
                        "hydra.run.dir=" + str(tmp_path / "run")], cwd=repo_root, capture_output=True, text=True,
                       timeout=120)
    assert r.returncode != 0 and "n_episodes must be a positive integer" in r.stderr
