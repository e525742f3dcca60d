"""The paper grid (issue 18): sweeps/paper.yaml, the seed-spread rule of the claims table, the report
on hand-made run directories with known numbers, finished-run detection, and (slow) a 2 x 2 grid
end to end with its resume."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from _runs import REPO, run
from anchoralign.analysis.aggregate import Stat, aggregate
from anchoralign.analysis.claims import (ARM_LABELS, DOES_NOT_HOLD, HOLDS, NOT_MEASURED, NOT_SHOWN, PAPER_CLAIMS,
                                         Claim, judge)
from anchoralign.analysis.paper_report import build_report, run_report
from anchoralign.analysis.paper_run import RunPlan, rollout_alignment
from anchoralign.evaluation.results import Cell, Results
from anchoralign.training.completion import RunDirConflict, config_digests, finished_metrics

CONF = REPO / "conf"
BASE = ["paths.output_dir=/tmp/unused", f"paths.root_dir={REPO}"]


def _compose(overrides: list[str]):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*BASE, *overrides], return_hydra_config=True)


def _paper_jobs(*cli: str) -> list[dict[str, str]]:
    params = OmegaConf.to_container(_compose(["+sweep=paper"]).hydra.sweeper.params)
    args = [f"{k}={v}" for k, v in params.items()] + list(cli)
    (batch,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(args), None)
    return [dict(o.split("=", 1) for o in job) for job in batch]


# ----------------------------------------------------------------------------- the sweep
def test_paper_sweep_is_every_arm_times_three_seeds_and_each_arm_composes() -> None:
    jobs = _paper_jobs()
    arms = list(dict.fromkeys(j["+experiment"] for j in jobs))
    assert arms[:7] == ["bc_baseline", "frozen_backbone", "anchor_only", "align_only", "anchor_align",
                        "ablation_shuffle", "ablation_scatter"]
    assert len(jobs) == 3 * len(arms) and {j["seed"] for j in jobs} == {"0", "1", "2"}
    for arm in arms:
        assert (CONF / "experiment" / f"{arm}.yaml").is_file(), arm
        assert arm in ARM_LABELS, f"{arm}: give it a short label in analysis/claims.ARM_LABELS"
        cfg = _compose(["+sweep=paper", f"+experiment={arm}", "seed=2"])
        assert cfg.tags == [arm] and cfg.skip_if_done is True and cfg.eval_at_end is False
        assert cfg.hydra.sweep.dir.endswith("outputs/paper/grid")
        assert cfg.hydra.runtime.choices.experiment == arm  # the job's subdir <arm>/seed<k>
        # one warm-up for every seed: its seed, the split and the warm-up's draws fixed; shuffling follows the seed
        assert (cfg.warmup_seed, cfg.data.split_seed, cfg.callbacks.head_warmup.seed, cfg.data.seed) == (0, 0, 0, 2)
        RunPlan(benchmarks=dict(cfg.after_train.paper.benchmarks),
                analyses=OmegaConf.to_container(cfg.after_train.paper.analyses),
                alignment_benchmark=cfg.after_train.paper.alignment_benchmark)
    # every arm a claim names is one the grid can run (a claim on an absent arm could never be measured)
    for c in PAPER_CLAIMS:
        assert c.a in ARM_LABELS and (c.b is None or c.b in ARM_LABELS), c.text


def test_run_plan_rejects_bad_input_before_any_rollout() -> None:
    with pytest.raises(ValueError, match="tabletop_prox.*not a conf/benchmark"):
        RunPlan(benchmarks={"tabletop_prox": 2}, analyses={}, alignment_benchmark=None)
    with pytest.raises(ValueError, match="episode count >= 1"):
        RunPlan(benchmarks={"tabletop": 0}, analyses={}, alignment_benchmark=None)
    with pytest.raises(ValueError, match="unknown.*'ckaa'"):
        RunPlan(benchmarks={"tabletop": 1}, analyses={"ckaa": {}}, alignment_benchmark=None)
    with pytest.raises(ValueError, match="alignment_benchmark='tabletop_pro' is not among"):
        RunPlan(benchmarks={"tabletop": 1}, analyses={}, alignment_benchmark="tabletop_pro")


# ----------------------------------------------------------------------------- the rule
def _s(*values: float) -> Stat:
    import statistics

    return Stat(mean=statistics.fmean(values), std=statistics.stdev(values) if len(values) > 1 else None,
                n=len(values), values=list(values))


def test_seed_spread_rule_holds_not_shown_does_not_hold() -> None:
    c = Claim("A > B", "p", "m", "a", b="b")
    # means 0.8 vs 0.5, stds 0.1 and 0.1: d = 0.3 > S = 0.2 -> holds
    v = judge(c, {"a": {"m": _s(0.7, 0.8, 0.9)}, "b": {"m": _s(0.4, 0.5, 0.6)}})
    assert v.verdict == HOLDS and v.diff == pytest.approx(0.3) and v.spread == pytest.approx(0.2)
    # d = 0.15 <= S = 0.2 -> not shown, though A's mean is higher
    v = judge(c, {"a": {"m": _s(0.55, 0.65, 0.75)}, "b": {"m": _s(0.4, 0.5, 0.6)}})
    assert v.verdict == NOT_SHOWN and v.diff == pytest.approx(0.15)
    # exactly touching bars (d == S) are inside the spread
    v = judge(c, {"a": {"m": _s(0.6, 0.7, 0.8)}, "b": {"m": _s(0.4, 0.5, 0.6)}})
    assert v.diff == pytest.approx(v.spread) and v.verdict == NOT_SHOWN
    # the opposite outside the spread
    v = judge(c, {"a": {"m": _s(0.1, 0.1)}, "b": {"m": _s(0.5, 0.5)}})
    assert v.verdict == DOES_NOT_HOLD and v.spread == 0.0
    # 0 % vs 0 % everywhere: no difference, nothing shown
    assert judge(c, {"a": {"m": _s(0.0, 0.0, 0.0)}, "b": {"m": _s(0.0, 0.0, 0.0)}}).verdict == NOT_SHOWN
    # one seed: no spread, not shown even with a large difference
    v = judge(c, {"a": {"m": _s(0.9)}, "b": {"m": _s(0.1, 0.2)}})
    assert v.verdict == NOT_SHOWN and "fewer than 2 seeds: a (n=1)" in v.reason
    assert judge(c, {"a": {"m": _s(0.9, 0.9)}}).verdict == NOT_MEASURED


def test_approx_and_threshold_claims() -> None:
    approx = Claim("A ≈ B", "p", "m", "a", kind="approx", b="b")
    assert judge(approx, {"a": {"m": _s(0.5, 0.7)}, "b": {"m": _s(0.55, 0.65)}}).verdict == HOLDS
    assert judge(approx, {"a": {"m": _s(0.9, 0.9)}, "b": {"m": _s(0.5, 0.5)}}).verdict == DOES_NOT_HOLD
    below = Claim("A < 0.5", "p", "m", "a", kind="below", threshold=0.5)
    assert judge(below, {"a": {"m": _s(0.1, 0.3)}}).verdict == HOLDS  # 0.2 ± 0.141 < 0.5
    assert judge(below, {"a": {"m": _s(0.3, 0.6)}}).verdict == NOT_SHOWN  # 0.45 ± 0.212 straddles 0.5
    above = Claim("A > 0", "p", "m", "a", kind="above", threshold=0.0, pct=False)
    assert judge(above, {"a": {"m": _s(-0.4, -0.2)}}).verdict == DOES_NOT_HOLD
    with pytest.raises(ValueError, match="compares two arms"):
        Claim("x", "p", "m", "a", kind="greater")


# ----------------------------------------------------------------------------- hand-made grid
def _job(root: Path, arm: str, seed: int, pro: float, plus: float, vqa: tuple[float, float], cka: list[float],
         align: float | None, train_s: float = 100.0, warmup: str | None = "store/ab12",
         warmup_times: dict[str, float] | None = None) -> None:
    d = root / arm / f"seed{seed}"
    (d / ".hydra").mkdir(parents=True)
    (d / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"+experiment={arm}", f"seed={seed}", "+sweep=paper"]))
    metrics = {"global_step": 50, "time_s": {"train": train_s, "total": train_s + 20},
               "vqa_curve": [{"step": 0, "accuracy": vqa[0], "retention": 1.0},
                             {"step": 50, "accuracy": vqa[1], "retention": vqa[1] / vqa[0]}],
               "vqa_accuracy_start": vqa[0], "vqa_accuracy_final": vqa[1], "vqa_retention_final": vqa[1] / vqa[0],
               "paper": {"cka": {"mean": sum(cka) / len(cka), "last_layer": cka[-1],
                                 "per_layer": {f"L{i:02d}": v for i, v in enumerate(cka, 1)}},
                         "wall_s": {"eval/tabletop_pro": 10.0},
                         "rollouts": {"tabletop_pro": {"episodes": 20, "env_steps": 4000}}}}
    if warmup is not None:
        metrics["head_warmup"] = {"store_entry": warmup, "val_loss_action_after": 0.1, **(warmup_times or {})}
    if align is not None:
        metrics["paper"]["rollout_alignment"] = {"benchmark": "tabletop_pro", "alignment_mean": align,
                                                 "success": pro, "pearson_r": 0.3}
    (d / "metrics.json").write_text(json.dumps(metrics))
    for bench, v in (("tabletop_pro", pro), ("tabletop_plus", plus)):
        cells = [Cell("s", "clean", 0, v, 10, successes=int(10 * v)), Cell("s", "position_swap", 1, v, 10)]
        summary = {"pooled": v, "axis_mean": v, "per_axis": {"position_swap": {"success_rate": v, "episodes": 10}}}
        Results(bench, "x", 10, cells, summary).save(d / "eval" / bench)


@pytest.fixture
def grid(tmp_path: Path) -> Path:
    # full vs BC on PRO: 0.70/0.80/0.90 vs 0.50/0.60/0.70 -> d = 0.2, S = 0.2: not shown (bars touch)
    # full vs BC on Plus: 0.9/0.9/0.9 vs 0.5/0.6/0.7 -> d = 0.3 > S = 0.1: holds
    # VQA retention: BC 0.1 (< 0.5 by far), full 0.8
    # The cost: full's seed 0 computed the warm-up (60 s of stages in its 160 s train stage), BC's seed 1 loaded
    # it after a 5 s wait; either way only the finetuning's 100 s (full) or 80 s (BC) per 50 steps counts.
    computed = {"locator_cache_s": 10.0, "locator_train_s": 20.0, "cache_s": 25.0, "train_s": 5.0}
    for s, (pro, plus) in enumerate([(0.7, 0.9), (0.8, 0.9), (0.9, 0.9)]):
        _job(tmp_path, "anchor_align", s, pro, plus, (0.5, 0.4), [0.95, 0.9], align=0.8,
             train_s=160.0 if s == 0 else 100.0, warmup_times=computed if s == 0 else None)
    for s, (pro, plus) in enumerate([(0.5, 0.5), (0.6, 0.6), (0.7, 0.7)]):
        _job(tmp_path, "bc_baseline", s, pro, plus, (0.5, 0.05), [0.6, 0.3], align=0.15, train_s=85.0 if s == 1 else 80.0,
             warmup=f"/elsewhere/store/{'cd34' if s == 2 else 'ab12'}",  # the same entry by its name, wherever the store
             warmup_times={"store_load_s": 5.0, **computed} if s == 1 else None)  # a loaded record keeps its maker's stages
    # one unfinished run (no metrics.json): reported as missing, not counted
    d = tmp_path / "anchor_only" / "seed0" / ".hydra"
    d.mkdir(parents=True)
    (d / "overrides.yaml").write_text(yaml.safe_dump(["+experiment=anchor_only", "seed=0"]))
    # one run still evaluating itself: its first suite is written, its metrics.json not yet
    _job(tmp_path, "cotrain_ki", 0, 0.2, 0.1, (0.5, 0.5), [0.5, 0.5], align=0.1)
    (tmp_path / "cotrain_ki" / "seed0" / "metrics.json").unlink()
    return tmp_path


def test_the_cost_per_step_counts_the_steps_the_timed_process_trained(tmp_path: Path) -> None:
    """A resumed run's train seconds are its last process's: divided by the steps that process trained, and a
    run that resumed at its last step (it trained none) gives no figure, not ~0 s a step."""
    from anchoralign.analysis.paper_report import COST, add_cost

    for s, (train_s, trained) in enumerate([(100.0, None), (30.0, 10), (0.3, 0)]):  # 50 steps in all, each
        _job(tmp_path, "bc_baseline", s, 0.5, 0.5, (0.5, 0.5), [0.9], align=None, train_s=train_s)
        if trained is not None:
            f = tmp_path / "bc_baseline" / f"seed{s}" / "metrics.json"
            f.write_text(json.dumps({**json.loads(f.read_text()), "steps_trained": trained}))
    agg = aggregate(tmp_path, finished_only=True)
    add_cost(agg)
    cost = agg.arms[0].metrics[COST]
    assert cost.n == 2 and sorted(cost.values) == pytest.approx([2.0, 3.0])  # 100 s / 50 steps, 30 s / 10


def _verdicts(data: dict) -> dict[str, str]:
    return {c["claim"]: c["verdict"] for c in data["claims"]}


def test_report_on_hand_made_grid(grid: Path, tmp_path: Path) -> None:
    agg = aggregate(grid, finished_only=True)
    arms = {a.arm: a for a in agg.arms}
    assert set(arms) == {"anchor_align", "bc_baseline"} and agg.missing == ["anchor_only/seed0", "cotrain_ki/seed0"]
    assert "cotrain_ki" in {a.arm for a in aggregate(grid).arms}  # without finished_only its suites count
    pro = arms["anchor_align"].metrics["eval/tabletop_pro/axis_mean"]
    assert (pro.mean, pro.n) == (pytest.approx(0.8), 3) and pro.std == pytest.approx(0.1)
    md, figs, data = build_report(grid)
    v = _verdicts(data)
    assert v["full > BC on perturbed success (PRO)"] == NOT_SHOWN
    assert v["full > BC on perturbed success (Plus)"] == HOLDS
    assert v["BC loses most held-out VQA (retains < 50 %)"] == HOLDS
    assert v["full keeps most held-out VQA (retains > 50 %)"] == HOLDS
    assert v["CKA: full > BC (text tokens, mean over layers)"] == HOLDS
    assert v["alignment: full > BC (rollouts, PRO)"] == HOLDS
    assert v["full > anchor-only (PRO)"] == NOT_MEASURED  # anchor_only never finished
    assert v["co-training + KI below BC on perturbed success (Plus)"] == NOT_MEASURED
    # the cost: 100 s / 50 steps vs 80 s / 50 steps of finetuning, from the runs' own timings, warm-ups left out
    cost = {a["arm"]: a["metrics"]["cost/s_per_step"] for a in data["aggregate"]["arms"]}
    assert cost["anchor_align"]["mean"] == pytest.approx(2.0) and cost["bc_baseline"]["mean"] == pytest.approx(1.6)
    assert cost["anchor_align"]["std"] == pytest.approx(0.0, abs=1e-12) and cost["bc_baseline"]["std"] == pytest.approx(0.0, abs=1e-12)
    # the table's cells: mean ± std in percent points with n
    assert "| full > BC on perturbed success (PRO) (`eval/tabletop_pro/axis_mean`) | LIBERO-PRO mean 71.9 vs 61.0" in md
    assert "full 80.0 ± 10.0 (n=3) vs BC 60.0 ± 10.0 (n=3) | **not shown** (d = +20.0 pp, S = 20.0 pp) |" in md
    assert "| BC 10.0 ± 0.0 (n=3) vs 50 | **holds** (d = +40.0 pp, S = 0.0 pp) |" in md  # retention 0.1 < 0.5
    assert md.rstrip().splitlines()[-1].startswith("| full costs less per step than co-training + KI")  # ends with the claims
    # which warm-up each run came from: 5 runs share one, BC's seed 2 had its own
    assert data["warmups"]["entries"] == {"ab12": ["anchor_align/seed0", "anchor_align/seed1", "anchor_align/seed2",
                                                   "bc_baseline/seed0", "bc_baseline/seed1"], "cd34": ["bc_baseline/seed2"]}
    assert "6 of 6 runs came from 2 head warm-up(s)" in md and "| `cd34` | bc_baseline/seed2 |" in md
    assert "6 finished runs in 2 arms" in md and "Not finished (no metrics.json yet): anchor_only/seed0, cotrain_ki/seed0." in md
    assert data["vqa_curves"]["bc_baseline"]["step"] == [0, 50]
    assert data["vqa_curves"]["bc_baseline"]["mean"] == pytest.approx([0.5, 0.05])
    assert set(figs) >= {"success_per_suite", "vqa_retention", "cka_per_layer", "alignment_vs_success", "cost_per_arm"}
    out = tmp_path / "analysis_out"
    run_report(dir=str(grid), out_dir=str(out), tensorboard=True)
    for d in (out, grid / "report"):
        assert (d / "report.md").read_text().count("| claim | paper's figure | ours (mean ± std, n) | holds here? |") == 1
        assert (d / "cka_per_layer.png").stat().st_size > 1000 and list((d / "tb").glob("events.*"))
        assert json.loads((d / "report.json").read_text())["claims"][0]["verdict"] == NOT_SHOWN


def test_rollout_alignment_pearson(tmp_path: Path) -> None:
    rows = [{"alignment": a, "success": s} for a, s in [(0.9, True), (0.8, True), (0.2, False), (0.1, False)]]
    rows.append({"alignment": None, "success": False})  # a rollout whose language head never answered
    f = tmp_path / "episodes.jsonl"
    f.write_text("\n".join(json.dumps(r) for r in rows))
    r = rollout_alignment(f)
    assert r["rollouts"] == 5 and r["rollouts_with_alignment"] == 4
    assert r["alignment_mean"] == pytest.approx(0.5) and r["success"] == pytest.approx(0.4)
    x, y = [0.9, 0.8, 0.2, 0.1], [1, 1, 0, 0]
    mx, my = sum(x) / 4, sum(y) / 4
    expect = sum((a - mx) * (b - my) for a, b in zip(x, y)) / math.sqrt(
        sum((a - mx) ** 2 for a in x) * sum((b - my) ** 2 for b in y))
    assert r["pearson_r"] == pytest.approx(expect)


def test_evaluation_steps_are_cached_with_their_parameters(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A re-run (requeued job, the grid command again) redoes only steps whose parameters changed
    or whose output is gone; the rollouts are faked, the cache logic is the real one."""
    import anchoralign.evaluation.runner as runner

    calls: list[tuple[str, int]] = []

    def fake_evaluate(policy, benchmark, episodes=None, out_dir=None, **_):
        calls.append((benchmark, episodes))
        cells = [Cell("s", "clean", 0, 0.5, episodes, successes=episodes // 2, mean_steps=10.0)]
        res = Results(benchmark, str(policy), episodes, cells, {"pooled": 0.5, "episodes": episodes}, wall_s=1.0)
        res.save(out_dir)
        return res

    monkeypatch.setattr(runner, "evaluate", fake_evaluate)
    from anchoralign.analysis.paper_run import evaluate_run

    kw = dict(run_dir=str(tmp_path), export_dir=str(tmp_path / "export"), analyses={})
    out = evaluate_run(benchmarks={"tabletop": 4, "tabletop_pro": 2}, **kw)
    assert calls == [("tabletop", 4), ("tabletop_pro", 2)]
    assert out["rollouts"]["tabletop"] == {"episodes": 4, "env_steps": 40, "success": 0.5, "wall_s": 1.0}
    evaluate_run(benchmarks={"tabletop": 4, "tabletop_pro": 2}, **kw)  # everything done: nothing runs
    assert len(calls) == 2
    evaluate_run(benchmarks={"tabletop": 4, "tabletop_pro": 3}, **kw)  # a changed count: that suite only
    assert calls[2:] == [("tabletop_pro", 3)]
    (tmp_path / "eval" / "tabletop" / "results.json").unlink()  # an output lost: redone
    evaluate_run(benchmarks={"tabletop": 4, "tabletop_pro": 3}, **kw)
    assert calls[3:] == [("tabletop", 4)]


# ----------------------------------------------------------------------------- finished runs
def test_finished_run_detection(tmp_path: Path) -> None:
    cfg = {"seed": 0, "trainer": {"max_steps": 5}, "after_train": {"paper": {"benchmarks": {"tabletop": 2}}},
           "paths": {"output_dir": str(tmp_path)}, "eval": {"workers": 2}}
    assert finished_metrics(tmp_path, cfg) is None  # nothing there yet
    (tmp_path / "metrics.json").write_text('{"global_step": 5, "config')  # cut short mid-write
    assert finished_metrics(tmp_path, cfg) is None
    (tmp_path / "metrics.json").write_text(json.dumps({"global_step": 5, "config_digest": config_digests(cfg)}))
    assert finished_metrics(tmp_path, cfg)["global_step"] == 5
    # where files go and how many workers run do not make it another run
    moved = {**cfg, "paths": {"output_dir": "/elsewhere"}, "eval": {"workers": 1}}
    assert finished_metrics(tmp_path, moved)["global_step"] == 5
    # other evaluation settings: run again (training resumes at its last step, evaluation is redone)
    assert finished_metrics(tmp_path, {**cfg, "after_train": {"paper": {"benchmarks": {"tabletop": 3}}}}) is None
    # another training config: refused, naming what to do
    with pytest.raises(RunDirConflict, match="another training config.*grid_name=NAME"):
        finished_metrics(tmp_path, {**cfg, "trainer": {"max_steps": 6}})


def test_digest_verdicts_of_nested_keys() -> None:
    """The head warm-up trains weights though it is a callback; the data's benchmark only says where to
    evaluate; the LoRA table is read through backbone.lora.enabled."""
    cfg = {"seed": 0, "data": {"root": "d", "benchmark": "tabletop"}, "backbone": {"lora": {"enabled": True}},
           "callbacks": {"progress": {"refresh": 1}, "head_warmup": {"steps": 2500}}}
    d0 = config_digests(cfg)

    def with_(**kw):
        return config_digests({**cfg, **kw})
    warm = with_(callbacks={"progress": {"refresh": 1}, "head_warmup": {"steps": 100}})
    assert warm["train"] != d0["train"] and warm["full"] != d0["full"]
    bar = with_(callbacks={"progress": {"refresh": 5}, "head_warmup": {"steps": 2500}})
    assert bar["train"] == d0["train"] and bar["full"] != d0["full"]
    bench = with_(data={"root": "d", "benchmark": None})
    assert bench["train"] == d0["train"] and bench["full"] != d0["full"]
    assert with_(data={"root": "e", "benchmark": "tabletop"})["train"] != d0["train"]
    assert with_(lora_for_finetune={"lora": True, "full": False}) == d0


# ----------------------------------------------------------------------------- slow: end to end
@pytest.fixture(scope="module")
def grid_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """8 synthetic episodes: the probes split episodes three ways, so 4 are too few."""
    from anchoralign.testing.lerobot import write_synthetic_dataset

    root = tmp_path_factory.mktemp("grid_lerobot") / "ds"
    write_synthetic_dataset(root, n_episodes=8, image_size=64, lengths=(16, 20), seed=2)
    return root


@pytest.mark.slow
def test_two_arm_two_seed_paper_grid_end_to_end(tmp_path: Path, grid_dataset: Path) -> None:
    """`train.py -m +sweep=paper` narrowed to 2 arms x 2 seeds at 4 steps, every suite at 1 episode per cell
    and a 5-step horizon; then the report; then the same command again skips all four runs."""
    sweep = tmp_path / "grid"
    vqa = tmp_path / "vqa"
    args = ["train.py", "-m", "+sweep=paper", "+experiment=bc_baseline,anchor_align", "seed=0,1",
            f"hydra.sweep.dir={sweep}", f"data.root={grid_dataset}", "data.collect=null", "data.batch_size=2",
            "data.num_workers=0", "data.val_num_workers=0", "backbone.pretrained=false", "logger=none",
            "callbacks.progress_bar=null", "callbacks.head_warmup.steps=0", "trainer.max_steps=4", "trainer.limit_val_batches=0",
            "callbacks.model_checkpoint.every_n_train_steps=2", "num_threads=1", "data.seed=${seed}",
            "++backbone.seed=${seed}", "callbacks.vqa_retention.every_n_steps=2",
            f"callbacks.vqa_retention.scorer_kwargs.corpus={vqa}", "callbacks.vqa_retention.scorer_kwargs.max_items=8",
            "callbacks.vqa_retention.scorer_kwargs.generate_scenes=12",
            "after_train.paper.benchmarks={tabletop: 1, tabletop_pro: 1, tabletop_plus: 1, tabletop_semantic: 1}",
            "after_train.paper.max_steps=5", "after_train.paper.workers=1",
            "after_train.paper.analyses.cka.max_episodes=2", "after_train.paper.analyses.probes.max_episodes=8",
            "after_train.paper.analyses.diagnostic.max_episodes=2"]
    run(args, timeout=3000)
    jobs = sorted(p.parent.relative_to(sweep).as_posix() for p in sweep.glob("*/seed*/metrics.json"))
    assert jobs == ["anchor_align/seed0", "anchor_align/seed1", "bc_baseline/seed0", "bc_baseline/seed1"]
    m = json.loads((sweep / "anchor_align" / "seed0" / "metrics.json").read_text())
    assert m["global_step"] == 4 and m["vqa_curve"][0]["step"] == 0 and m["vqa_curve"][-1]["step"] == 4
    assert {k: v["episodes"] for k, v in m["paper"]["rollouts"].items()} == {
        "tabletop": 1, "tabletop_pro": 10, "tabletop_plus": 36, "tabletop_semantic": 11}
    assert len(m["paper"]["cka"]["per_layer"]) >= 2 and "peak_r2" in m["paper"]["probes"]
    assert m["paper"]["rollout_alignment"]["rollouts"] == 10
    out = run(["analyze.py", "analysis=report", f"dir={sweep}", f"hydra.run.dir={tmp_path / 'rep'}"])
    assert "| claim | paper's figure | ours (mean ± std, n) | holds here? |" in out.stdout
    data = json.loads((sweep / "report" / "report.json").read_text())
    arms = {a["arm"]: a for a in data["aggregate"]["arms"]}
    assert set(arms) == {"bc_baseline", "anchor_align"}
    assert arms["anchor_align"]["metrics"]["eval/tabletop_plus/axis_mean"]["n"] == 2
    assert (sweep / "report" / "success_per_suite.png").is_file()
    stamp = {j: (sweep / j / "metrics.json").stat().st_mtime_ns for j in jobs}
    again = run(args, timeout=600)
    log = again.stdout + again.stderr  # Hydra logs to the console (stdout)
    assert log.count("already holds a finished run of this config") == 4, log[-3000:]
    assert stamp == {j: (sweep / j / "metrics.json").stat().st_mtime_ns for j in jobs}
