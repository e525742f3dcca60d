"""The label-vision VQA benchmark: label images round-trip to the patch targets, every arm runs."""

import pytest
import torch

from experiments.oracle_vision_vqa import ARMS, GRID, LabelVision, main, sincos_2d, to_label_images
from anchoralign.data.vqa import collect_vqa
from anchoralign.training.pretrain_vlm import load_split

# A research probe (experiments/), not the product: its end-to-end runs are minutes on a CPU.
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("vqa") / "c"
    collect_vqa(n_scenes=8, out=out, seed=0, image_size=32, heldout_fraction=0.25, progress=False)
    return out


def test_label_images_carry_the_patch_targets(corpus):
    ds = load_split(corpus, "train", patch_grid=GRID)
    to_label_images(ds)
    assert ds.images.shape[2:] == (3, 32, 32) and ds.images.dtype == torch.uint8
    assert int(ds.dense["patch_kind"].max()) > 0  # objects are labelled, not only background
    vision = LabelVision(4, GRID, 64, 64, "learned")
    images = ds.collate(list(range(len(ds))))["images"]  # float in [0, 1], as training feeds them
    seen = []
    vision.colour.forward = lambda ids: seen.append(ids) or torch.zeros(*ids.shape, 4)
    vision.kind.forward = lambda ids: seen.append(ids) or torch.zeros(*ids.shape, 4)
    vision(images.flatten(0, 1))
    n = images.shape[0]
    assert torch.equal(seen[0].reshape(n, -1), ds.dense["patch_colour"]) and torch.equal(seen[1].reshape(n, -1), ds.dense["patch_kind"])


def test_sincos_positions_are_distinct_and_fixed():
    pe = sincos_2d(GRID, 16)
    assert pe.shape == (GRID * GRID, 16)
    d = torch.cdist(pe, pe) + torch.eye(GRID * GRID)
    assert float(d.min()) > 0.05  # no two patches share a code
    assert "pos" not in dict(LabelVision(16, GRID, 4, 4, "sincos").named_parameters())
    with pytest.raises(ValueError, match="divisible by 4"):
        sincos_2d(GRID, 6)


def test_every_arm_runs_and_reports(corpus, capsys):
    rows = main(["--corpus", str(corpus), "--steps", "3", "--eval-every", "2", "--eval-items", "8"])
    assert [r["arm"] for r in rows] == list(ARMS)
    for r in rows:
        assert [s for s, _ in r["curve"]] == [0, 2, 3] and 0.0 <= r["accuracy"] <= 1.0 and r["questions"] > 8
        assert set(r["per_type"]) >= {"colour", "relation"}
    assert "| sincos |" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="unknown arm"):
        main(["--corpus", str(corpus), "--arms", "learned,perfect"])
