"""benchmarks.pretrain_speed: bad arguments are refused before anything runs; the slow tier runs two arms."""

import json

import pytest

from anchoralign.benchmarks.pretrain_speed import main

from _runs import REPO


def test_bad_arguments_say_what_to_do(tmp_path):
    with pytest.raises(SystemExit, match="unknown arm"):
        main(["--arms", "1x1,4x4"])
    with pytest.raises(SystemExit, match="at least 12"):
        main(["--steps", "5"])
    with pytest.raises(SystemExit, match="no such file; run this benchmark from the top of a checkout"):
        main(["--train-script", str(tmp_path / "train.py")])
    (tmp_path / "c").mkdir()
    with pytest.raises(SystemExit, match="no meta.json there; render one with `python collect.py kind=vqa"):
        main(["--corpus", str(tmp_path / "c"), "--train-script", str(REPO / "train.py")])


@pytest.mark.slow
@pytest.mark.subprocess
@pytest.mark.mujoco
@pytest.mark.ddp
def test_one_process_and_two_ddp_processes_report_their_steps(tmp_path, capsys):
    from anchoralign.data.vqa import collect_vqa

    collect_vqa(n_scenes=24, out=tmp_path / "c", seed=0, image_size=128, heldout_fraction=0.25, progress=False)
    assert json.loads((tmp_path / "c" / "meta.json").read_text())["n_scenes"] == 24
    rows = main(["--corpus", str(tmp_path / "c"), "--stage", "towers", "--steps", "12", "--arms", "1x1,ddp2x1",
                 "--train-script", str(REPO / "train.py")])
    assert [(r["arm"], r["processes"], r["scenes_per_step"]) for r in rows] == [("1x1", 1, 8), ("ddp2x1", 2, 16)]
    assert all(r["s_per_step"] > 0 for r in rows)
    assert "ddp2x1" in capsys.readouterr().out.split("vs first")[1]  # the table's rows
