"""RLDS without TensorFlow: TFRecord framing/CRC, the Example proto, features.json, the LIBERO reader,
and RLDS -> LeRobot v3 conversion."""

from __future__ import annotations

import io
import json
import pickle
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest
from PIL import Image

from anchoralign.data.episodes import DatasetFormatError, EpisodeSource
from anchoralign.data.rlds import tfrecord as tfr
from anchoralign.data.rlds.example import Example, encode_example, parse_example
from anchoralign.data.rlds.features import FeatureSpec, decode_tensor, num_steps, parse_features_json
from anchoralign.testing.rlds import encode_libero_episode, libero_features_json, write_libero_rlds
from anchoralign.data.rlds.reader import RLDSEpisodeSource

NAME = "libero_spatial_no_noops"


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("ANCHORALIGN_CACHE_DIR", str(tmp_path / "cache"))


@pytest.fixture
def fx(tmp_path):
    return write_libero_rlds(tmp_path / "rlds", name=NAME, episode_lengths=(6, 9, 5), shard_sizes=(2, 1))


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


# ------------------------------------------------------------------------------------------ TFRecord


def test_masked_crc32c_matches_hand_computed_value():
    # crc32c("123456789") = 0xE3069283 (the standard check value); rotate right 15, add 0xA282EAD8.
    assert tfr.masked_crc32c(b"123456789") == 0xC78AB0E5
    assert tfr.masked_crc32c(b"") == 0xA282EAD8


def test_framing_round_trip_and_layout(tmp_path):
    recs = [b"", b"x", bytes(range(256)) * 7, b"\x00\x00tail\x00"]
    p = tmp_path / "a.tfrecord"
    with tfr.TFRecordWriter(p) as w:
        for r in recs:
            w.write(r)
    raw = p.read_bytes()
    assert len(raw) == sum(len(r) + 16 for r in recs)
    # First record: length 0, its masked CRC, no data, masked CRC of b"".
    assert raw[:16] == struct.pack("<Q", 0) + struct.pack("<I", tfr.masked_crc32c(struct.pack("<Q", 0))) + \
        struct.pack("<I", 0xA282EAD8)
    assert list(tfr.iter_records(p)) == recs
    idx = tfr.scan_index(p)
    assert idx.tolist() == [[0, 0], [16, 1], [33, 1792], [1841, 7]]
    f = tfr.TFRecordFile.open(p)
    assert len(f) == 4 and [f[i] for i in (3, 0, 2, 1)] == [recs[3], recs[0], recs[2], recs[1]]
    with pytest.raises(IndexError):
        f[4]


def test_corrupt_data_crc_names_file_record_and_offset(tmp_path):
    p = tmp_path / "shard.tfrecord"
    with tfr.TFRecordWriter(p) as w:
        for r in (b"a" * 10, b"b" * 20, b"c" * 30):
            w.write(r)
    _flip(p, 26 + 12 + 5)  # inside record 1's payload (record 1 starts at 26)
    with pytest.raises(tfr.TFRecordError) as e:
        list(tfr.iter_records(p))
    msg = str(e.value)
    assert str(p) in msg and "record 1" in msg and "byte offset 26" in msg and "data CRC" in msg
    assert e.value.record_index == 1 and e.value.offset == 26
    f = tfr.TFRecordFile.open(p)
    assert f[0] == b"a" * 10 and f[2] == b"c" * 30
    with pytest.raises(tfr.TFRecordError, match="record 1"):
        f[1]
    assert len(list(tfr.iter_records(p, verify=False))) == 3  # the data CRC check is what caught it


def test_corrupt_length_and_truncation(tmp_path):
    p = tmp_path / "s.tfrecord"
    with tfr.TFRecordWriter(p) as w:
        w.write(b"x" * 10)
        w.write(b"y" * 10)
    good = p.read_bytes()
    _flip(p, 26 + 2)  # length field of record 1
    with pytest.raises(tfr.TFRecordError, match="length CRC"):
        tfr.scan_index(p)
    p.write_bytes(good[:-3])
    for fn in (tfr.scan_index, lambda q: list(tfr.iter_records(q))):
        with pytest.raises(tfr.TFRecordError, match=r"record 1 \(byte offset 26\).*truncated"):
            fn(p)
    p.write_bytes(good[:30])  # cut inside a header
    with pytest.raises(tfr.TFRecordError, match="truncated header"):
        tfr.scan_index(p)


def test_index_cache_is_used_and_invalidated(tmp_path, monkeypatch):
    p = tmp_path / "s.tfrecord"
    with tfr.TFRecordWriter(p) as w:
        w.write(b"12345")
    cache = tmp_path / "idx"
    assert tfr.load_index(p, cache).tolist() == [[0, 5]]
    assert len(list(cache.glob("*.npy"))) == 1
    calls = []
    real = tfr.scan_index
    monkeypatch.setattr(tfr, "scan_index", lambda q: calls.append(q) or real(q))
    assert tfr.load_index(p, cache).tolist() == [[0, 5]] and calls == []  # served from the cache
    with open(p, "ab") as f:  # the file changes: size differs, so the entry is stale
        f.write(struct.pack("<Q", 3) + struct.pack("<I", tfr.masked_crc32c(struct.pack("<Q", 3))) + b"abc" +
                struct.pack("<I", tfr.masked_crc32c(b"abc")))
    assert tfr.load_index(p, cache).tolist() == [[0, 5], [21, 3]] and len(calls) == 1


# ------------------------------------------------------------------------------------------ Example


def test_example_wire_format_matches_hand_encoding():
    # Example{features{feature{"a": float_list{1.0}}}}, bytes worked out by hand from the proto field numbers:
    # Example.features=1, Features.feature=1 (map entry key=1, value=2), Feature.float_list=2, FloatList.value=1.
    floats = bytes.fromhex("0a0f" "0a0d" "0a0161" "1208" "1206" "0a04" "0000803f")
    assert encode_example({"a": np.array([1.0], np.float32)}) == floats
    # int64_list is field 3, packed varints (300 = ac 02); bytes_list is field 1.
    assert encode_example({"b": np.array([1, 300])}) == bytes.fromhex("0a0e0a0c0a016212071a050a0301ac02")
    assert encode_example({"c": [b"xy", b""]}) == bytes.fromhex("0a0f0a0d0a016312080a060a0278790a00")
    got = parse_example(floats)
    assert list(got) == ["a"] and got["a"].dtype == np.float32 and got["a"].tolist() == [1.0]


def test_example_round_trip_keeps_bytes_exact():
    feats = {
        "f": np.array([[0.5, -2.0], [3.25, 1e-3]], np.float32),
        "i": np.array([True, False, True]),
        "one": [b"\x00raw\x00\x00"],  # a 1-element list stays a list; trailing NULs survive
        "t": ["Héllo", "w"],
    }
    got = parse_example(encode_example(feats))
    assert np.array_equal(got["f"], feats["f"].reshape(-1))
    assert got["i"].dtype == np.int64 and got["i"].tolist() == [1, 0, 1]
    assert got["one"] == [b"\x00raw\x00\x00"]
    assert [b.decode() for b in got["t"]] == ["Héllo", "w"]
    ex = Example()
    ex.features.feature["empty"]  # a Feature with no list set
    assert parse_example(ex.SerializeToString()) == {"empty": []}
    with pytest.raises(TypeError, match="'bad'"):
        encode_example({"bad": 3.0})


# ------------------------------------------------------------------------------------------ features.json


def test_features_json_libero_tree():
    f = parse_features_json(libero_features_json(256))
    img = f["steps/observation/image"]
    assert (img.kind, img.shape, img.dtype, img.encoding, img.sequence) == ("image", (256, 256, 3), "uint8", "jpeg",
                                                                           "steps")
    assert f["steps/action"].shape == (7,) and f["steps/observation/state"].shape == (8,)
    assert f["steps/is_first"].shape == () and f["steps/is_first"].dtype == "bool"
    assert f["steps/language_instruction"].kind == "text"
    assert f["episode_metadata/file_path"].sequence is None
    assert len(f.step_keys()) == 11
    with pytest.raises(DatasetFormatError, match="steps/observation/depth.*pick one of"):
        f["steps/observation/depth"]
    # pythonClassName is optional; the content key decides the type.
    bare = {"featuresDict": {"features": {"x": {"tensor": {"shape": {"dimensions": ["2"]}, "dtype": "float32"}}}}}
    assert parse_features_json(bare)["x"].encoding == "none"
    with pytest.raises(DatasetFormatError, match="unsupported TFDS feature"):
        parse_features_json({"featuresDict": {"features": {"v": {"video": {}}}}})


def test_decode_tensor_encodings():
    x = np.arange(12, dtype=np.float32).reshape(3, 2, 2) - 4.5
    for enc, pack in (("bytes", lambda b: b), ("zlib", zlib.compress)):
        spec = FeatureSpec("steps/x", "tensor", (2, 2), "float32", enc, "steps")
        assert np.array_equal(decode_tensor(spec, [pack(s.astype("<f4").tobytes()) for s in x], "f"), x)
    spec = FeatureSpec("steps/b", "tensor", (), "bool", "none", "steps")
    assert decode_tensor(spec, np.array([1, 0, 1]), "f").tolist() == [True, False, True]
    spec = FeatureSpec("steps/a", "tensor", (7,), "float32", "none", "steps")
    with pytest.raises(DatasetFormatError, match="steps/a"):
        num_steps(spec, np.zeros(10, np.float32), "f")


# ------------------------------------------------------------------------------------------ reader


def test_reader_round_trips_the_fixture(fx):
    src = RLDSEpisodeSource(fx.builder_dir.parents[1], name=NAME)
    assert isinstance(src, EpisodeSource)
    assert src.num_episodes == 3 and src.camera_names == ("front", "wrist") and src.fps == 20.0
    assert [src.episode_length(e) for e in range(3)] == [6, 9, 5]
    for e, ep in enumerate(fx.episodes):
        a = src.actions(e)
        assert a.dtype == np.float32 and a.shape == (len(ep.actions), 7)
        assert np.array_equal(a[:, :6], ep.actions[:, :6])
        assert np.array_equal(src.states(e), ep.states)
        assert src.instruction(e) == ep.instruction.lower()
        assert src.encoded_frames(e, "front") == ep.image_jpegs
        for t in (0, len(ep.actions) - 1):
            im = src.frame_images(e, t)
            assert im["front"].dtype == np.uint8 and im["front"].shape == (32, 32, 3)
            assert np.array_equal(im["front"], np.asarray(Image.open(io.BytesIO(ep.image_jpegs[t]))))
            assert np.array_equal(im["wrist"], np.asarray(Image.open(io.BytesIO(ep.wrist_jpegs[t]))))
            assert np.abs(im["front"].astype(int) - ep.images[t]).mean() < 3.0  # JPEG q95
    assert src.step_feature(1, "steps/is_last").tolist() == [False] * 8 + [True]
    assert src.step_feature(2, "episode_metadata/file_path") == ["/data/libero/demo_2.hdf5"]
    # Workers get a pickled copy; it reads the same values.
    clone = pickle.loads(pickle.dumps(src))
    assert np.array_equal(clone.frame_images(2, 4)["wrist"], src.frame_images(2, 4)["wrist"])
    with pytest.raises(IndexError):
        src.frame_images(0, 6)


def test_libero_gripper_mapping_numbers(fx):
    src = RLDSEpisodeSource(fx.builder_dir)
    raw = fx.episodes[0].actions[:, 6]
    assert raw.tolist() == [-1, -1, -1, 1, 1, 1]  # LIBERO: -1 opens, +1 closes
    assert src.actions(0)[:, 6].tolist() == [0, 0, 0, 1, 1, 1]  # ours: 1 = closed
    other = RLDSEpisodeSource(fx.builder_dir, gripper_convention="-1_1")  # CALVIN-style: +1 opens
    assert other.actions(0)[:, 6].tolist() == [1, 1, 1, 0, 0, 0]


def test_gripper_intermediate_values_map_linearly_and_clip(tmp_path):
    fx = write_libero_rlds(tmp_path, episode_lengths=(6,), shard_sizes=(1,))
    fx.episodes[0].actions[:, 6] = [-1.0, -0.5, 0.0, 0.5, 1.0, 1.5]
    with tfr.TFRecordWriter(fx.shard_paths[0]) as w:
        w.write(encode_libero_episode(fx.episodes[0]))
    assert RLDSEpisodeSource(fx.builder_dir).actions(0)[:, 6].tolist() == [0.0, 0.25, 0.5, 0.75, 1.0, 1.0]


def test_libero10_stem_and_root_forms(tmp_path):
    fx = write_libero_rlds(tmp_path, name="libero_10_no_noops", builder_name="liber_o10", episode_lengths=(3, 4),
                           shard_sizes=(1, 1), version="1.0.0")
    assert fx.shard_paths[0].name == "liber_o10-train.tfrecord-00000-of-00002"
    for src in (RLDSEpisodeSource(fx.builder_dir), RLDSEpisodeSource(tmp_path / "libero_10_no_noops"),
                RLDSEpisodeSource(tmp_path, name="libero_10_no_noops", version="1.0.0")):
        assert src.num_episodes == 2 and src.episode_length(1) == 4
    with pytest.raises(DatasetFormatError, match="dataset_info.json"):
        RLDSEpisodeSource(tmp_path, name="libero_goal_no_noops")


def test_shard_lengths_mismatch_errors(fx):
    info_path = fx.builder_dir / "dataset_info.json"
    good = json.loads(info_path.read_text())
    bad = json.loads(info_path.read_text())
    bad["splits"][0]["shardLengths"] = ["3", "1"]
    info_path.write_text(json.dumps(bad))
    with pytest.raises(DatasetFormatError) as e:
        RLDSEpisodeSource(fx.builder_dir)
    assert "shardLengths" in str(e.value) and "00000-of-00002" in str(e.value) and "holds 2 records" in str(e.value)
    bad["splits"][0]["shardLengths"] = ["1", "1", "1"]  # 3 shards listed, 2 files on disk
    info_path.write_text(json.dumps(bad))
    with pytest.raises(DatasetFormatError, match=r"lists 3 shards.*missing"):
        RLDSEpisodeSource(fx.builder_dir)
    info_path.write_text(json.dumps(good))
    fx.shard_paths[1].unlink()
    with pytest.raises(DatasetFormatError, match="missing"):
        RLDSEpisodeSource(fx.builder_dir)


def test_corrupt_tfrecord_fails_before_training(fx):
    shard = fx.shard_paths[0]
    _flip(shard, 12 + 100)  # inside the payload of episode 0
    src = RLDSEpisodeSource(fx.builder_dir)  # headers are intact: the layout checks pass
    with pytest.raises(tfr.TFRecordError) as e:
        src.episode_length(0)  # the first full pass (lengths/stats) checks every record's CRC
    assert str(shard) in str(e.value) and "record 0" in str(e.value) and "CRC" in str(e.value)


def test_key_map_errors_and_explicit_mapping(fx):
    with pytest.raises(DatasetFormatError, match="steps/observation/depth"):
        RLDSEpisodeSource(fx.builder_dir, cameras={"front": "steps/observation/depth"})
    with pytest.raises(DatasetFormatError, match=r"steps/observation/joint_state.*dimension 7, ours is 8.*indices"):
        RLDSEpisodeSource(fx.builder_dir, state_key="steps/observation/joint_state")
    src = RLDSEpisodeSource(fx.builder_dir, state_key="steps/observation/joint_state",
                            state_indices=[0, 1, 2, 3, 4, 5, 6, 6])
    assert np.array_equal(src.states(1)[:, 7], fx.episodes[1].joint_states[:, 6])
    with pytest.raises(ValueError, match="gripper convention"):
        RLDSEpisodeSource(fx.builder_dir, gripper_convention="open")


def test_nan_action_names_file_and_field(tmp_path):
    fx = write_libero_rlds(tmp_path, episode_lengths=(4, 4), shard_sizes=(2,))
    fx.episodes[1].actions[2, 3] = np.nan
    with tfr.TFRecordWriter(fx.shard_paths[0]) as w:
        for ep in fx.episodes:
            w.write(encode_libero_episode(ep))
    src = RLDSEpisodeSource(fx.builder_dir)
    with pytest.raises(DatasetFormatError) as e:
        src.actions(0)
    msg = str(e.value)
    assert str(fx.shard_paths[0]) in msg and "steps/action" in msg and "step 2, dim 3" in msg


@pytest.mark.skipif(
    __import__("importlib").util.find_spec("tensorflow_datasets") is None,
    reason="tensorflow-datasets not installed (the optional `rlds` extra); cross-check skipped")
def test_matches_tensorflow_datasets(fx):  # pragma: no cover - needs the heavy extra
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(fx.builder_dir))
    ours = RLDSEpisodeSource(fx.builder_dir)
    episodes = list(tfds.as_numpy(builder.as_dataset(split="train", shuffle_files=False)))
    assert len(episodes) == ours.num_episodes
    for e, episode in enumerate(episodes):
        steps = list(episode["steps"])
        assert len(steps) == ours.episode_length(e)
        act = np.stack([s["action"] for s in steps])
        assert np.array_equal(act[:, :6], ours.actions(e)[:, :6])
        assert np.array_equal(np.clip((act[:, 6] + 1) / 2, 0, 1), ours.actions(e)[:, 6])
        assert np.array_equal(np.stack([s["observation"]["state"] for s in steps]), ours.states(e))
        assert steps[0]["language_instruction"].decode().lower() == ours.instruction(e)
        for t in (0, len(steps) - 1):  # TF's and Pillow's JPEG decoders may differ by rounding
            diff = np.abs(steps[t]["observation"]["image"].astype(int) - ours.frame_images(e, t)["front"])
            assert diff.mean() < 1.0


# ------------------------------------------------------------------------------------------ conversion


@pytest.mark.subprocess
def test_convert_cli_round_trips_through_lerobot_reader(tmp_path):
    from anchoralign.data.lerobot.reader import LeRobotSource

    fx = write_libero_rlds(tmp_path / "rlds", name=NAME, image_size=64, episode_lengths=(5, 7), shard_sizes=(1, 1))
    out = tmp_path / "lerobot"
    r = subprocess.run([sys.executable, "-m", "anchoralign.data.rlds.convert", f"src={fx.builder_dir}",
                        f"out={out}", "codec=h264"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "wrote 2 episodes / 12 frames" in r.stdout
    rl, lr = RLDSEpisodeSource(fx.builder_dir), LeRobotSource(out)
    assert lr.num_episodes == 2 and lr.fps == 20 and lr.camera_names == ("front", "wrist")
    for e in range(2):
        assert lr.episode_length(e) == rl.episode_length(e)
        assert np.array_equal(lr.actions(e), rl.actions(e))  # gripper already ours: 0/1
        assert np.array_equal(lr.states(e), rl.states(e))
        assert lr.instruction(e) == rl.instruction(e)
        for t in range(rl.episode_length(e)):
            a, b = rl.frame_images(e, t), lr.frame_images(e, t)
            for cam in ("front", "wrist"):
                assert np.abs(a[cam].astype(int) - b[cam]).mean() < 6.0  # lossy video, CRF 20


# ------------------------------------------------------------------------------------------ data=rlds_libero


def test_data_config_rlds_libero_gives_batches(fx, conf_dir):
    from hydra.utils import instantiate
    from omegaconf import OmegaConf

    from anchoralign.data.schema import Batch

    cfg = OmegaConf.load(conf_dir / "data" / "rlds_libero.yaml")
    cfg.root = str(fx.builder_dir)
    cfg.seed = 0  # the run-level seed the data config follows (train.yaml sets it)
    cfg.num_workers, cfg.val_num_workers, cfg.batch_size, cfg.image_size = 0, 0, 4, 16
    cfg.val_fraction = 0.3
    dm = instantiate(cfg)
    dm.setup("fit")
    assert isinstance(dm.source, RLDSEpisodeSource) and len(dm.train_episodes) == 2 and len(dm.val_episodes) == 1
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch)
    assert batch.images.shape == (4, 2, 3, 16, 16) and batch.actions.shape == (4, 8, 7)
    assert batch.proprio.shape == (4, 8)
    assert set(batch.actions[..., 6][~batch.action_is_pad].tolist()) <= {0.0, 1.0}  # gripper not normalised
    assert all(i == i.lower() for i in batch.instructions)


def test_decode_size_uses_jpeg_draft(tmp_path):
    fx = write_libero_rlds(tmp_path, episode_lengths=(3,), shard_sizes=(1,), image_size=64)
    full = RLDSEpisodeSource(fx.builder_dir).frame_images(0, 1)["front"]
    small = RLDSEpisodeSource(fx.builder_dir, decode_size=16).frame_images(0, 1)["front"]
    assert full.shape == (64, 64, 3) and small.shape == (16, 16, 3)  # 1/4 scale, both sides >= 16
    ref = np.asarray(Image.fromarray(full).resize((16, 16), Image.BOX)).astype(int)
    assert np.abs(small.astype(int) - ref).mean() < 6.0
    assert RLDSEpisodeSource(fx.builder_dir, decode_size=40).frame_images(0, 0)["wrist"].shape == (64, 64, 3)


def test_missing_metadata_and_unknown_split(fx):
    with pytest.raises(DatasetFormatError, match=r"splits.*no split 'val'"):
        RLDSEpisodeSource(fx.builder_dir, split="val")
    (fx.builder_dir / "features.json").unlink()
    with pytest.raises(DatasetFormatError, match=r"features.json.*file missing"):
        RLDSEpisodeSource(fx.builder_dir)
    (fx.builder_dir / "dataset_info.json").write_text("{not json")
    with pytest.raises(DatasetFormatError, match=r"dataset_info.json.*not valid JSON"):
        RLDSEpisodeSource(fx.builder_dir)


def test_reopen_uses_numeric_cache_and_frame_spans(fx, monkeypatch):
    import anchoralign.data.rlds.reader as reader_mod

    src = RLDSEpisodeSource(fx.builder_dir)
    want = src.frame_images(1, 4)
    monkeypatch.setattr(reader_mod, "parse_example", lambda *_: pytest.fail("parsed a whole record"))
    again = RLDSEpisodeSource(fx.builder_dir)  # values from the disk cache, frames by byte span
    assert np.array_equal(again.actions(2), src.actions(2)) and again.instruction(0) == src.instruction(0)
    got = again.frame_images(1, 4)
    assert all(np.array_equal(got[c], want[c]) for c in ("front", "wrist"))
    monkeypatch.undo()
    del again._num["frame_spans"]  # the whole-record path gives the same frames
    got = again.frame_images(1, 4)
    assert all(np.array_equal(got[c], want[c]) for c in ("front", "wrist"))
