"""The no-VLM visual BC baseline: instruction parsing, FiLM conditioning, one run end to end."""

import pytest
import torch

from experiments.visual_bc import FiLMCNNPolicy, main, spatial_softmax, target_words
from anchoralign.data.collect import collect_demos
from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

# A research probe (experiments/), not the product: its end-to-end runs are minutes on a CPU.
pytestmark = pytest.mark.slow


def test_target_words_reads_the_instruction():
    c, s = target_words("pick up the green mug and place it on the plate")
    assert (COLOURS[c], SHAPES[s]) == ("green", "mug")
    with pytest.raises(ValueError, match="names no target"):
        target_words("tidy up the table")


def test_film_starts_unconditioned_and_then_follows_the_target():
    torch.manual_seed(0)
    m = FiLMCNNPolicy(chunk_size=4, image_size=32)
    x, p = torch.rand(1, 2, 3, 32, 32), torch.zeros(1, 8)
    a = m(x, ["pick up the red cube and place it on the plate"], p)
    b = m(x, ["pick up the blue bowl and place it on the plate"], p)
    assert a.shape == (1, 4, 7) and torch.equal(a, b)  # zero-initialised FiLM
    torch.nn.init.normal_(m.colour.weight, std=0.5)
    a = m(x, ["pick up the red cube and place it on the plate"], p)
    b = m(x, ["pick up the blue cube and place it on the plate"], p)
    assert float((a - b).abs().max().detach()) > 1e-3


def test_spatial_softmax_reads_where_each_map_peaks():
    maps = torch.full((1, 2, 8, 8), -50.0)
    maps[0, 0, 0, 7] = 50.0  # top right: x = +1, y = -1
    maps[0, 1, 7, 0] = 50.0  # bottom left
    torch.testing.assert_close(spatial_softmax(maps), torch.tensor([[[1.0, -1.0], [-1.0, 1.0]]]), atol=1e-4, rtol=0)
    m = FiLMCNNPolicy(chunk_size=4, image_size=32, channels=(16, 32, 32), pool="spatial_softmax", keypoints=8)
    assert m(torch.rand(3, 2, 3, 32, 32), ["pick up the red cube"] * 3, torch.zeros(3, 8)).shape == (3, 4, 7)
    assert m.mlp[0].in_features == 2 * 8 * 2 + 8  # cameras x keypoints x (x, y) + proprio
    with pytest.raises(ValueError, match="pool must be"):
        FiLMCNNPolicy(pool="max")


def test_one_dataset_trains_and_is_evaluated(tmp_path, capsys):
    root = tmp_path / "demos"
    collect_demos(n_episodes=3, out=root, seed=0, image_size=32, progress=False)
    rows = main(["--data", str(root), "--steps", "3", "--batch-size", "8", "--episodes", "1", "--workers", "1",
                 "--loader-workers", "0", "--pool", "spatial_softmax", "--crop-area", "0.9", "--replan-every", "4",
                 "--eval-seed", "2"])
    (r,) = rows
    assert r["episodes"] == 3 and 0 < r["train_episodes"] < 3
    assert r["train_l1"] > 0 and r["val_l1"] > 0 and 0.0 <= r["success"] <= 1.0
    assert "| demos (train) |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no LeRobot dataset"):
        main(["--data", str(tmp_path / "nowhere")])

