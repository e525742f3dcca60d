"""The no-VLM visual BC baseline: instruction parsing, FiLM conditioning, one run end to end."""

import pytest
import torch

from experiments.visual_bc import FiLMCNNPolicy, main, target_words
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


def test_one_dataset_trains_and_is_evaluated(tmp_path, capsys):
    root = tmp_path / "demos"
    collect_demos(n_episodes=3, out=root, seed=0, image_size=32, progress=False)
    rows = main(["--data", str(root), "--steps", "3", "--batch-size", "8", "--episodes", "1", "--workers", "1",
                 "--loader-workers", "0"])
    (r,) = rows
    assert r["episodes"] == 3 and 0 < r["train_episodes"] < 3
    assert r["train_l1"] > 0 and r["val_l1"] > 0 and 0.0 <= r["success"] <= 1.0
    assert "| demos (train) |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="no LeRobot dataset"):
        main(["--data", str(tmp_path / "nowhere")])

