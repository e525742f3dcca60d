"""The towers' object-shape probe runs every arm on a small corpus and reports its curve."""

import numpy as np
import pytest

from anchoralign.benchmarks.tower_shapes import ARMS, main
from anchoralign.data.vqa import collect_vqa

pytestmark = pytest.mark.mujoco


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("vqa") / "c"
    collect_vqa(n_scenes=8, out=out, seed=0, image_size=32, heldout_fraction=0.25, progress=False)
    return out


def test_every_arm_runs_and_reports(corpus, capsys):
    rows = main(["--corpus", str(corpus), "--steps", "4", "--eval-every", "2", "--batch", "4"])
    assert [r["arm"] for r in rows] == list(ARMS)
    by = {r["arm"]: r for r in rows}
    assert by["patch4"]["tokens_per_image"] == 4 * by["default"]["tokens_per_image"] == 64  # 32 px corpus
    assert by["patch4_merge2"]["tokens_per_image"] == by["default"]["tokens_per_image"]
    assert by["patch4_merge2"]["patches_per_image"] == by["patch4"]["patches_per_image"]
    for r in rows:
        assert [s for s, _ in r["curve"]] == [0, 2, 4] and 0.0 <= r["final"] <= 1.0 and r["eval_objects"] > 0
    for r in rows:  # the final accuracy split by visible pixels and by camera: the bins cover every object
        by = r["shape_by"]
        assert sum(v[1] for k, v in by.items() if k.endswith("px")) == by["front"][1] + by["wrist"][1] == r["eval_objects"]
        for cam in ("front", "wrist"):  # the confusion matrix counts that camera's objects; its diagonal, the hits
            conf = np.array(by[f"confusion_{cam}"])
            assert conf.sum() == by[cam][1] and abs(np.trace(conf) / conf.sum() - by[cam][0]) < 1e-6
        acc = sum(by[k][0] * by[k][1] for k in ("front", "wrist")) / r["eval_objects"]
        assert abs(acc - r["final"]) < 1e-6
    assert "| shipped_frozen |" in capsys.readouterr().out


def test_unknown_arm_is_named(corpus):
    with pytest.raises(SystemExit, match="unknown arm"):
        main(["--corpus", str(corpus), "--arms", "default,huge"])
