"""analysis=aggregate on a synthetic multirun directory: exact means, sample stds and seed counts."""

import csv
import json
import math
from pathlib import Path

import pytest
import yaml

from anchoralign.analysis.aggregate import aggregate, run_aggregate, to_markdown
from anchoralign.evaluation.results import Cell, Results


def _job(root: Path, num: int, overrides: list[str], metrics: dict | None, success: float | None = None) -> None:
    d = root / str(num)
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    if metrics is not None:
        (d / "metrics.json").write_text(json.dumps(metrics))
    if success is not None:
        cells = [Cell(suite="s", axis="clean", level=0, success_rate=success, episodes=10)]
        Results("tabletop_plus", "x.ckpt", 10, cells, {"clean": success, "per_axis": {"clean": {"success_rate": success, "episodes": 10}}}).save(d / "eval" / "tabletop_plus")


@pytest.fixture
def multirun(tmp_path: Path) -> Path:
    const = ["trainer.max_steps=5", "+sweep=multi_seed"]
    # 2 arms x 2 seeds, plus a third BC seed with no metrics yet (a job still running).
    _job(tmp_path, 0, ["+experiment=bc_baseline", "seed=0", *const], {"val/loss": 1.0, "train": {"loss": 2.0}}, 0.5)
    _job(tmp_path, 1, ["+experiment=bc_baseline", "seed=1", *const], {"val/loss": 3.0, "train": {"loss": 4.0}}, 0.7)
    _job(tmp_path, 2, ["+experiment=anchor_align", "seed=0", *const], {"val/loss": 0.5, "train": {"loss": 1.0}}, 0.9)
    _job(tmp_path, 3, ["+experiment=anchor_align", "seed=1", *const], {"val/loss": 0.7, "train": {"loss": 1.0}}, 1.0)
    _job(tmp_path, 4, ["+experiment=bc_baseline", "seed=2", *const], None)
    (tmp_path / "multirun.yaml").write_text("hydra: {}\n")
    return tmp_path


def test_mean_std_n_per_arm(multirun: Path) -> None:
    agg = aggregate(multirun)
    arms = {a.arm: a for a in agg.arms}
    assert list(arms) == ["bc_baseline", "anchor_align"]
    bc, aa = arms["bc_baseline"], arms["anchor_align"]
    assert bc.seeds == ["0", "1"] and aa.seeds == ["0", "1"]
    assert bc.metrics["val/loss"].mean == pytest.approx(2.0)
    assert bc.metrics["val/loss"].std == pytest.approx(math.sqrt(2.0))  # sample std of {1, 3}
    assert aa.metrics["val/loss"].mean == pytest.approx(0.6)
    assert aa.metrics["val/loss"].std == pytest.approx(math.sqrt(0.02))
    assert aa.metrics["train/loss"].std == pytest.approx(0.0)
    assert bc.metrics["eval/tabletop_plus/clean"].mean == pytest.approx(0.6)
    assert aa.metrics["eval/tabletop_plus/per_axis/clean/success_rate"].mean == pytest.approx(0.95)
    assert "eval/tabletop_plus/per_axis/clean/episodes" in agg.metric_names
    assert agg.missing == ["4"]


def test_single_seed_has_no_std_and_constant_overrides_name_no_arm(tmp_path: Path) -> None:
    _job(tmp_path, 0, ["+experiment=anchor_align", "seed=3", "objective.lambda_align=0.02"], {"m": 1.5})
    agg = aggregate(tmp_path)
    (arm,) = agg.arms
    assert arm.arm == "all" and arm.metrics["m"].n == 1 and arm.metrics["m"].std is None
    assert "1.5000 |" in to_markdown(agg)


def test_grid_arms_are_the_varying_overrides(tmp_path: Path) -> None:
    n = 0
    for la in ("0.1", "0.3"):
        for seed in ("0", "1"):
            _job(tmp_path, n, ["+experiment=anchor_align", f"objective.lambda_anchor={la}", f"seed={seed}"], {"m": float(n)})
            n += 1
    agg = aggregate(tmp_path, metrics=["m"])
    assert [a.arm for a in agg.arms] == ["objective.lambda_anchor=0.1", "objective.lambda_anchor=0.3"]
    assert [a.metrics["m"].mean for a in agg.arms] == [0.5, 2.5]


def test_a_metric_only_one_arm_has_is_left_out_of_the_others(tmp_path: Path) -> None:
    # co-training logs a VQA loss BC has not; one co-training seed also lacks it (an older run)
    _job(tmp_path, 0, ["+experiment=bc_baseline", "seed=0"], {"m": 1.0})
    _job(tmp_path, 1, ["+experiment=bc_baseline", "seed=1"], {"m": 3.0})
    _job(tmp_path, 2, ["+experiment=cotrain", "seed=0"], {"m": 2.0, "loss_vqa": 0.25})
    _job(tmp_path, 3, ["+experiment=cotrain", "seed=1"], {"m": 4.0})
    arms = {a.arm: a for a in aggregate(tmp_path).arms}
    assert set(arms["bc_baseline"].metrics) == {"m"} and arms["bc_baseline"].metrics["m"].mean == pytest.approx(2.0)
    vqa = arms["cotrain"].metrics["loss_vqa"]
    assert (vqa.mean, vqa.n, vqa.std) == (0.25, 1, None) and arms["cotrain"].metrics["m"].n == 2
    assert "| bc_baseline |" in to_markdown(aggregate(tmp_path))


def test_files_written(multirun: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    out = tmp_path_factory.mktemp("agg")
    run_aggregate(dir=multirun, out_dir=out, metrics=["val/*", "eval/*/clean"], digits=3)
    md = (out / "aggregate.md").read_text()
    assert "| bc_baseline | 2 | 0.600 ± 0.141 | 2.000 ± 1.414 |" in md
    rows = list(csv.DictReader((out / "aggregate.csv").open()))
    row = next(r for r in rows if r["arm"] == "anchor_align" and r["metric"] == "val/loss")
    assert float(row["mean"]) == pytest.approx(0.6) and row["n"] == "2"
    data = json.loads((out / "aggregate.json").read_text())
    assert data["arms"][0]["metrics"]["val/loss"]["values"] == [1.0, 3.0]


def test_bad_dir_errors_name_the_problem(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no such directory"):
        aggregate(tmp_path / "nope")
    with pytest.raises(FileNotFoundError, match="no job directory"):
        aggregate(tmp_path)
    with pytest.raises(ValueError, match="needs dir="):
        run_aggregate(dir=None)
