"""The spatial-reads diagnostic (experiments/): its probe must tell a linear signal from noise."""

import numpy as np
import pytest

from experiments.spatial_reads import answer_axis, main, ridge_r2

pytestmark = pytest.mark.slow  # a research probe (experiments/), as the other probes' tests


def test_ridge_r2_finds_a_linear_read_and_not_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 16))
    y = np.stack([x[:, 0] - 0.5 * x[:, 3], rng.normal(size=400)], 1)
    r2 = ridge_r2(x, y, groups=np.arange(400) // 4)
    assert r2[0] > 0.99 and r2[1] < 0.05


def test_answers_split_by_axis():
    assert answer_axis("relation", "is the red mug left of the can ?", "yes") == "y"
    assert answer_axis("relation", "is the red mug behind the can ?", "no") == "x"
    assert answer_axis("gripper", "which way is the can from the gripper ?", "right") == "y"
    assert answer_axis("direction", "which way is the can from the mug ?", "backward") == "x"
    assert answer_axis("gripper", "which way is the gripper from the can ?", "up") == "z"
    assert answer_axis("where", "where is the can ?", "front left") is None


@pytest.mark.mujoco
def test_main_prints_the_tables(tmp_path, capsys):
    from anchoralign.data.vqa import collect_vqa
    from anchoralign.models.backbones.tiny import build_tiny_vlm

    collect_vqa(n_scenes=6, out=tmp_path / "c", seed=0, image_size=64, heldout_fraction=0.5, progress=False)
    build_tiny_vlm(seed=0, image_size=64).save_pretrained(tmp_path / "bb")
    main(["--backbone", str(tmp_path / "bb"), "--corpus", str(tmp_path / "c"), "--scenes", "2"])
    out = capsys.readouterr().out
    assert "(heldout, 2 scenes)" in out and "| pooled object tokens, camera 0 |" in out
    assert "| where | row word (x) |" in out
