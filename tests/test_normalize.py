"""q01/q99 normalisation: formula, constant dims, gripper passthrough, serialisation, sources."""

import numpy as np
import pytest
import torch

from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.reader import LeRobotSource
from anchoralign.testing.lerobot import write_synthetic_dataset
from anchoralign.data.normalize import NormStats


def _stats():
    a_lo = np.array([-1.0, -2.0, 0.0, 0.5, -0.1, -0.3, 0.0])
    a_hi = np.array([1.0, 2.0, 4.0, 0.5, 0.1, 0.3, 1.0])  # dim 3 constant
    p_lo = np.linspace(-1, 0, 8)
    p_hi = np.linspace(0.5, 2, 8)
    return NormStats(a_lo, a_hi, p_lo, p_hi)


def test_formula_clip_constant_and_gripper():
    ns = _stats()
    x = np.array([[0.0, 1.0, 1.0, 0.5, 0.2, -0.3, 0.7]], dtype=np.float32)
    y = ns.normalize_action(x)
    exp = [2 * (0 + 1) / (2 + 1e-8) - 1, 2 * 3 / (4 + 1e-8) - 1, 2 * 1 / (4 + 1e-8) - 1, 0.0, 1.0, -1.0, 0.7]
    np.testing.assert_allclose(y[0], exp, atol=1e-6)
    assert y.dtype == np.float32
    # the gripper is untouched, even outside [-1, 1]
    assert ns.normalize_action(np.array([0, 0, 0, 0, 0, 0, 3.0]))[-1] == 3.0


def test_roundtrip_inside_bounds_numpy_and_torch():
    ns = _stats()
    rng = np.random.default_rng(0)
    x = rng.uniform(ns.action_q01, ns.action_q99, (50, 7)).astype(np.float32)
    x[:, 3] = 0.5
    back = ns.unnormalize_action(ns.normalize_action(x))
    np.testing.assert_allclose(back, x, atol=1e-5)
    xt = torch.from_numpy(x)
    yt = ns.normalize_action(xt)
    assert isinstance(yt, torch.Tensor) and yt.dtype == torch.float32
    np.testing.assert_allclose(yt.numpy(), ns.normalize_action(x), atol=1e-6)
    np.testing.assert_allclose(ns.unnormalize_action(yt).numpy(), back, atol=1e-5)
    p = rng.uniform(ns.proprio_q01, ns.proprio_q99, (20, 8))
    np.testing.assert_allclose(ns.unnormalize_proprio(ns.normalize_proprio(p)), p, atol=1e-6)
    # batched [B, K, 7] chunks broadcast over the last dim
    chunk = torch.zeros(2, 4, 7)
    assert ns.normalize_action(chunk).shape == (2, 4, 7)


def test_unnormalize_clips_model_outputs():
    ns = _stats()
    out = ns.unnormalize_action(np.array([[5.0, -5.0, 0, 0, 0, 0, 0.9]]))
    np.testing.assert_allclose(out[0, :2], [1.0 + 1e-8 / 2 * 1, -2.0], atol=1e-6)
    assert out[0, 3] == pytest.approx(0.5)  # constant dim -> its value
    assert out[0, 6] == pytest.approx(0.9)


def test_json_roundtrip(tmp_path):
    ns = _stats()
    ns.save(tmp_path / "n.json")
    back = NormStats.load(tmp_path / "n.json")
    assert back.to_dict() == ns.to_dict()
    assert NormStats.from_dict(ns.to_dict()).action_mask.tolist() == [True] * 6 + [False]
    with pytest.raises(ValueError, match="shape"):
        NormStats(np.zeros(6), np.ones(6), np.zeros(8), np.ones(8))
    with pytest.raises(ValueError, match="lacks"):
        NormStats.from_dict({"action_q01": [0] * 7})


def test_from_source_equals_stats_json(tmp_path):
    eps = write_synthetic_dataset(tmp_path / "d", n_episodes=3, image_size=16)
    src = LeRobotSource(tmp_path / "d")
    a = NormStats.from_source(src)
    b = NormStats.from_lerobot_stats(tmp_path / "d" / L.STATS_PATH)
    acts = np.concatenate([e.actions for e in eps]).astype(np.float64)
    np.testing.assert_allclose(a.action_q01, np.quantile(acts, 0.01, axis=0))
    np.testing.assert_allclose(a.action_q01, b.action_q01, atol=1e-9)
    np.testing.assert_allclose(a.proprio_q99, b.proprio_q99, atol=1e-9)
    y = a.normalize_action(src.actions(0))
    assert y[:, :6].min() >= -1 and y[:, :6].max() <= 1
    np.testing.assert_array_equal(y[:, 6], src.actions(0)[:, 6])
