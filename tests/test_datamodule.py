"""AnchorAlignDataModule over a synthetic LeRobot v3 dataset: split, chunks, normalisation, workers."""

import functools
import json

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from anchoralign.data.chunking import ChunkDataset
from anchoralign.data.datamodule import AnchorAlignDataModule, split_episodes
from anchoralign.data.lerobot.reader import LeRobotSource
from anchoralign.testing.lerobot import write_synthetic_dataset
from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Batch
from anchoralign.data.transforms import ImageAugment


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    root = tmp_path_factory.mktemp("dm") / "ds"
    return root, write_synthetic_dataset(root, n_episodes=6, image_size=16, lengths=(10, 14), seed=2)


def _dm(root, **kw):
    kw.setdefault("num_workers", 0)
    kw.setdefault("val_num_workers", 0)
    return AnchorAlignDataModule(root=root, source=functools.partial(LeRobotSource), chunk_size=4,
                                 batch_size=5, val_fraction=0.34, **kw)


def test_split_by_episode_is_seeded_and_disjoint():
    a = split_episodes(10, 0.2, seed=0)
    assert a == split_episodes(10, 0.2, seed=0)
    assert a != split_episodes(10, 0.2, seed=1)
    train, val = a
    assert len(val) == 2 and sorted(train + val) == list(range(10)) and not set(train) & set(val)
    assert split_episodes(1, 0.5, 0) == ([0], [])


def test_batches_chunks_and_normalisation(ds):
    root, eps = ds
    dm = _dm(root, augment=None)
    dm.setup("fit")
    assert len(dm.val_episodes) == 2 and not set(dm.train_episodes) & set(dm.val_episodes)
    ns = dm.norm_stats
    acts = np.concatenate([e.actions for e in eps]).astype(np.float64)
    np.testing.assert_allclose(ns.action_q99, np.quantile(acts, 0.99, axis=0))
    batch = next(iter(dm.train_dataloader()))
    assert isinstance(batch, Batch) and len(batch) == 5
    assert batch.images.shape == (5, 2, 3, 16, 16) and batch.images.dtype == torch.float32
    assert batch.actions.shape == (5, 4, 7) and batch.action_is_pad.shape == (5, 4)
    assert batch.proprio.shape == (5, 8)
    for b in range(5):
        e, t = int(batch.episode_index[b]), int(batch.frame_index[b])
        assert e in dm.train_episodes
        T = len(eps[e].actions)
        idx = np.minimum(np.arange(t, t + 4), T - 1)
        np.testing.assert_allclose(batch.actions[b].numpy(), ns.normalize_action(eps[e].actions[idx]), atol=1e-6)
        np.testing.assert_array_equal(batch.action_is_pad[b].numpy(), np.arange(t, t + 4) > T - 1)
        np.testing.assert_allclose(batch.proprio[b].numpy(), ns.normalize_proprio(eps[e].states[t]), atol=1e-6)
        assert batch.instructions[b] == eps[e].task


def test_chunk_end_padding(ds):
    root, eps = ds
    src = LeRobotSource(root)
    cd = ChunkDataset(src, NormStats.from_source(src), chunk_size=4, episodes=[0])
    T = len(eps[0].actions)
    last = cd[T - 1]
    assert last.action_is_pad.tolist() == [False, True, True, True]
    assert torch.equal(last.actions[1], last.actions[0])  # the edge action repeats
    assert cd[T - 4].action_is_pad.tolist() == [False] * 4
    assert len(cd) == T


def test_val_is_not_augmented_train_is(ds):
    root, _ = ds
    dm = _dm(root, augment={"crop_area": 0.9})
    dm.setup("fit")
    assert isinstance(dm.augment, ImageAugment) and dm.val_set.augment is None
    src = dm.source

    def raw(e, t):
        return torch.stack([torch.from_numpy(src.frame_images(e, t)[c]).permute(2, 0, 1).float() / 255
                            for c in ("front", "wrist")])

    vb = next(iter(dm.val_dataloader()))
    for b in range(len(vb)):
        assert torch.equal(vb.images[b], raw(int(vb.episode_index[b]), int(vb.frame_index[b])))
    tb = next(iter(dm.train_dataloader()))
    for b in range(len(tb)):
        r = raw(int(tb.episode_index[b]), int(tb.frame_index[b]))
        assert (tb.images[b] - r).abs().mean() > 1e-3  # augmented, each camera of each sample
        assert tb.images[b].min() >= 0 and tb.images[b].max() <= 1


@pytest.mark.subprocess
def test_workers_are_seeded_and_decode_after_fork(ds):
    root, _ = ds
    runs = []
    for _ in range(2):
        dm = _dm(root, augment={}, num_workers=2, val_num_workers=1, seed=7)
        dm.setup("fit")
        dm.source.frame_images(0, 0)  # decoders open in the parent before the fork
        batches = list(dm.train_dataloader())
        runs.append(batches)
        assert sum(len(b) for b in batches) == len(dm.train_set)
        assert len(next(iter(dm.val_dataloader()))) > 0
    for a, b in zip(*runs):
        assert torch.equal(a.episode_index, b.episode_index) and torch.equal(a.frame_index, b.frame_index)
        assert torch.equal(a.images, b.images)  # augmentation seeded per worker


def test_state_dict_carries_norm_stats(ds, tmp_path):
    root, _ = ds
    dm = _dm(root)
    dm.setup("fit")
    state = dm.state_dict()
    computed = dm.norm_stats
    assert NormStats.from_dict(state["norm_stats"]).to_dict() == dm.norm_stats.to_dict()
    other = NormStats(np.full(7, -3.0), np.full(7, 3.0), np.full(8, -3.0), np.full(8, 3.0))
    dm.load_state_dict({"norm_stats": other.to_dict()})
    assert dm.norm_stats.to_dict() == other.to_dict()
    s = dm.train_set[0]
    np.testing.assert_allclose(s.proprio.numpy(), other.normalize_proprio(dm.source.states(s.episode_index)[0]),
                               atol=1e-6)
    other.save(tmp_path / "ns.json")
    dm2 = _dm(root, norm_stats=str(tmp_path / "ns.json"))
    dm2.setup("fit")
    assert dm2.norm_stats.to_dict() == other.to_dict()
    dm3 = _dm(root, norm_stats="stats_json")
    dm3.setup("fit")
    np.testing.assert_allclose(dm3.norm_stats.action_q01, computed.action_q01, atol=1e-9)


@pytest.mark.parametrize("group", ["lerobot", "tabletop"])
def test_hydra_configs_instantiate(ds, conf_dir, group):
    root, _ = ds
    with initialize_config_dir(config_dir=str(conf_dir / "data"), version_base="1.3"):
        cfg = compose(config_name=group, overrides=[f"root={root}", "num_workers=0", "val_num_workers=0",
                                                    "image_size=16", "seed=0"])  # train.yaml's run seed
    dm = instantiate(cfg)
    assert isinstance(dm, AnchorAlignDataModule)
    dm.prepare_data()  # a dataset is present: nothing to collect
    dm.setup("fit")
    # VLA-Adapter's random crop, except on the tabletop data, where the target locator reads positions
    assert isinstance(dm.augment, ImageAugment) and dm.augment.crop_area == {"lerobot": 0.9, "tabletop": 1.0}[group]
    b = next(iter(dm.train_dataloader()))
    assert b.images.shape[1:] == (2, 3, 16, 16) and b.actions.shape[1:] == (8, 7)


def test_prepare_data_collects_when_absent(tmp_path, monkeypatch):
    import anchoralign.data.collect as collect

    calls = []

    def fake_collect(out, **kw):
        calls.append((out, kw))
        write_synthetic_dataset(out, n_episodes=2, image_size=16)

    monkeypatch.setattr(collect, "collect_demos", fake_collect)
    dm = _dm(tmp_path / "tt", collect={"n_episodes": 2, "seed": 3})
    dm.prepare_data()
    assert calls == [(tmp_path / "tt", {"n_episodes": 2, "seed": 3})]
    dm.prepare_data()  # present now: not collected again
    assert len(calls) == 1
    dm.setup("fit")
    assert dm.source.num_episodes == 2
    # a dataset whose summary says another recipe is refused before anything reads it
    from anchoralign.data.collect import SUMMARY_FILE

    (tmp_path / "tt" / SUMMARY_FILE).write_text(json.dumps({"kind": "demos", "seed": 3, "image_size": 16}))
    _dm(tmp_path / "tt", collect={"n_episodes": 2, "seed": 3, "image_size": 16, "aim_noise": 0.0}).prepare_data()
    with pytest.raises(ValueError, match=r"collected with aim_noise=0.0 \(data.collect.aim_noise=0.02\)"):
        _dm(tmp_path / "tt", collect={"seed": 3, "aim_noise": 0.02}).prepare_data()
    with pytest.raises(ValueError, match=r"seed=3 \(data.collect.seed=4\).*delete that folder"):
        _dm(tmp_path / "tt", collect={"seed": 4}).prepare_data()
    # and one with fewer (or more) demos than data.collect.n_episodes asks for (a folder of an older default)
    (tmp_path / "tt" / SUMMARY_FILE).write_text(json.dumps({"kind": "demos", "seed": 3, "episodes_kept": 2}))
    _dm(tmp_path / "tt", collect={"n_episodes": 2, "seed": 3}).prepare_data()
    with pytest.raises(ValueError, match=r"collected with n_episodes=2 \(data.collect.n_episodes=200\)"):
        _dm(tmp_path / "tt", collect={"n_episodes": 200, "seed": 3}).prepare_data()
    assert len(calls) == 1


def test_every_format_gives_the_same_batch_schema(ds, tmp_path, conf_dir, monkeypatch):
    """LeRobot v3 (ours), LeRobot v2.1 and RLDS (LIBERO-like fixture) through the same configs."""
    from anchoralign.testing.lerobot import write_synthetic_v21
    from anchoralign.testing.rlds import write_libero_rlds

    monkeypatch.setenv("ANCHORALIGN_CACHE_DIR", str(tmp_path / "cache"))
    root, _ = ds
    write_synthetic_v21(tmp_path / "v21", n_episodes=3, image_size=16)
    write_libero_rlds(tmp_path / "rlds", episode_lengths=(6, 9, 5), shard_sizes=(2, 1), image_size=32)
    rlds_root = tmp_path / "rlds" / "libero_spatial_no_noops" / "1.0.0"
    batches = {}
    for name, group, r in (("v3", "lerobot", root), ("v21", "lerobot", tmp_path / "v21"),
                           ("rlds", "rlds_libero", rlds_root)):
        with initialize_config_dir(config_dir=str(conf_dir / "data"), version_base="1.3"):
            cfg = compose(config_name=group, overrides=[f"root={r}", "num_workers=0", "val_num_workers=0",
                                                        "image_size=16", "batch_size=4", "val_fraction=0", "seed=0"])
        dm = instantiate(cfg)
        dm.setup("fit")
        batches[name] = next(iter(dm.train_dataloader()))
    ref = batches["v3"]
    for name, b in batches.items():
        assert isinstance(b, Batch), name
        for f in ("images", "proprio", "actions", "action_is_pad", "episode_index", "frame_index"):
            x, y = getattr(b, f), getattr(ref, f)
            assert x.shape == y.shape and x.dtype == y.dtype, (name, f, x.shape, y.shape)
        assert all(isinstance(s, str) and s for s in b.instructions)
        g = b.actions[..., 6]
        assert g.min() >= 0 and g.max() <= 1, name  # every source mapped into our gripper convention


def test_analyses_select_the_runs_own_validation_episodes(ds):
    """CKA, probes and the diagnostic on episodes=val read the episodes the run held out: its split seed and
    fraction, whatever seed the analysis itself runs with."""
    from anchoralign.analysis.loading import select_episodes

    root, _ = ds
    dm = _dm(root, seed=0, split_seed=3)
    dm.setup("fit")
    other = split_episodes(dm.source.num_episodes, dm.val_fraction, 0)[1]
    assert other != dm.val_episodes  # the analysis seed's split would be another one
    for analysis_seed in (0, 5):
        assert select_episodes(dm.source, "val", None, analysis_seed, dm) == dm.val_episodes
        assert select_episodes(dm.source, "train", None, analysis_seed, dm) == dm.train_episodes
    sub = select_episodes(dm.source, "train", 2, 5, dm)
    assert len(sub) == 2 and set(sub) <= set(dm.train_episodes)
    with pytest.raises(ValueError, match="split"):
        select_episodes(dm.source, "val", None, 0)
