"""The vision-needle probe: the easy arms must learn (else the probe, not the VLM, is broken)."""

import pytest

from experiments.vision_needle import main, make_batch

# A research probe (experiments/), not the product: its end-to-end runs are minutes on a CPU.
pytestmark = pytest.mark.slow


def test_batches_put_the_colour_in_exactly_one_patch():
    import torch

    img, y, where = make_batch(4, 4, solid=False, g=torch.Generator().manual_seed(0))
    front = img[:, 0]
    for i in range(4):
        r, c = divmod(int(where[i]), 8)
        changed = (front[i] != 0.8).any(0)
        assert changed.sum() <= 16 and changed[r * 8 : r * 8 + 8, c * 8 : c * 8 + 8].sum() == changed.sum()
    assert (img[:, 1] == 0.8).all()  # the wrist image is blank


def test_solid_and_patch_probe_arms_learn(capsys):
    rows = {r["arm"]: r for r in main(["--steps", "40", "--batch", "16", "--arms", "solid,patch_probe"])}
    assert rows["solid"]["accuracy"] >= 0.9 and rows["patch_probe"]["accuracy"] >= 0.9
    assert "| solid |" in capsys.readouterr().out


def test_unknown_arm_is_refused():
    with pytest.raises(SystemExit):
        main(["--arms", "nope"])
