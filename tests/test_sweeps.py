"""sweeps/ as the Hydra group `sweep`: each grid composes over train.yaml and expands to the paper's jobs;
the launcher presets compose with the submitit 1.2.0 fields; a 2 x 2 multirun aggregates."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from hydra import compose, initialize_config_dir
from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import OmegaConf

from _runs import EXACT_RESUME, REPO, STANDIN, metrics, run, tiny_dataset, tiny_train_args  # noqa: F401
from anchoralign.analysis.aggregate import aggregate

CONF = REPO / "conf"
BASE = ["paths.output_dir=/tmp/unused", f"paths.root_dir={REPO}"]


def _compose(overrides: list[str], hydra_cfg: bool = True):
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        return compose("train", overrides=[*BASE, *overrides], return_hydra_config=hydra_cfg)


def _jobs(sweep: str, *cli: str) -> list[dict[str, str]]:
    """The jobs Hydra's basic sweeper makes of a sweep config plus command-line overrides."""
    params = OmegaConf.to_container(_compose([f"+sweep={sweep}"]).hydra.sweeper.params)
    args = [f"{k}={v}" for k, v in params.items()] + list(cli)
    (batch,) = BasicSweeper.split_arguments(OverridesParser.create().parse_overrides(args), None)
    return [dict(o.split("=", 1) for o in job) for job in batch]


def test_sweep_group_resolves_through_conf_symlink() -> None:
    assert (CONF / "sweep").resolve() == (REPO / "sweeps").resolve()
    assert {p.stem for p in (REPO / "sweeps").glob("*.yaml")} >= {"ablation_grid", "multi_seed", "lambda_grid"}


def test_ablation_grid_is_the_papers_seven_arms() -> None:
    jobs = _jobs("ablation_grid")
    arms = [j["+experiment"] for j in jobs]
    assert arms == ["bc_baseline", "frozen_backbone", "anchor_only", "align_only", "anchor_align",
                    "ablation_shuffle", "ablation_scatter"]
    # every arm composes to the objective/ablation it claims
    want = {"bc_baseline": (0.0, 0.0, "none"), "anchor_only": (0.1, 0.0, "none"), "align_only": (0.0, 0.02, "none"),
            "anchor_align": (0.1, 0.02, "none"), "ablation_shuffle": (0.1, 0.02, "shuffle"),
            "ablation_scatter": (0.1, 0.02, "scatter"), "frozen_backbone": (0.0, 0.0, "none")}
    for arm, (la, lal, abl) in want.items():
        cfg = _compose([f"+experiment={arm}"], hydra_cfg=False)
        assert (cfg.objective.lambda_anchor, cfg.objective.lambda_align, cfg.ablation.name) == (la, lal, abl), arm
    assert _compose(["+experiment=frozen_backbone"], hydra_cfg=False).policy.finetune == "frozen"


def test_multi_seed_is_five_seeds_of_bc_and_full() -> None:
    jobs = _jobs("multi_seed")
    assert len(jobs) == 10
    assert {(j["+experiment"], j["seed"]) for j in jobs} == {
        (a, str(s)) for a in ("bc_baseline", "anchor_align") for s in range(5)}
    # command-line sweeps of the same keys take precedence (how tests and users narrow a grid)
    assert _jobs("multi_seed", "+experiment=anchor_align", "seed=0,1") == [
        {"+experiment": "anchor_align", "seed": "0"}, {"+experiment": "anchor_align", "seed": "1"}]


def test_lambda_grid_sweeps_the_objectives_real_keys() -> None:
    jobs = _jobs("lambda_grid")
    assert len(jobs) == 9
    assert {j["objective.lambda_anchor"] for j in jobs} == {"0.03", "0.1", "0.3"}
    assert {j["objective.lambda_align"] for j in jobs} == {"0.005", "0.02", "0.08"}
    cfg = _compose(["+experiment=anchor_align", "objective.lambda_anchor=0.3", "objective.lambda_align=0.005"], False)
    assert (cfg.objective.lambda_anchor, cfg.objective.lambda_align) == (0.3, 0.005)


def test_slurm_launcher_preset_has_submitit_1_2_0_fields() -> None:
    cfg = _compose(["hydra/launcher=slurm", "trainer=ddp", "trainer.devices=8", "trainer.num_nodes=2"])
    lc = cfg.hydra.launcher
    assert lc._target_.endswith("submitit_launcher.SlurmLauncher")
    assert (lc.tasks_per_node, lc.gpus_per_node, lc.nodes) == (8, 8, 2)  # = trainer.devices / num_nodes
    assert lc.max_num_timeout > 0 and lc.timeout_min > 0 and lc.mem_gb > 0 and lc.cpus_per_task > 0
    assert "srun_args" not in lc and "python" not in lc  # not in the 1.2.0 release
    assert any("bin/activate" in line for line in lc.setup)
    local = _compose(["hydra/launcher=local"]).hydra.launcher
    assert local._target_.endswith("submitit_launcher.LocalLauncher")


def test_trainer_presets_extend_default() -> None:
    for name, accel, strategy in (("ddp", "gpu", "ddp_find_unused_parameters_true"),
                                  ("ddp_cpu", "cpu", "ddp_find_unused_parameters_true")):
        t = _compose([f"trainer={name}"], hydra_cfg=False).trainer
        assert (t.accelerator, t.strategy, t._target_) == (accel, strategy, "lightning.pytorch.Trainer"), name
        assert t.max_steps == _compose([], hydra_cfg=False).trainer.max_steps  # inherited from default
    fsdp = _compose(["trainer=fsdp"], hydra_cfg=False).trainer
    assert fsdp.strategy._target_ == "lightning.pytorch.strategies.FSDPStrategy"


# Slow tier: it passes alone and beside test_train/test_eval_cli, but inside the whole default suite
# submitit's local controller finds its job folder missing (cause not found yet). The same launcher
# code path runs for real in `make test-slurm` (tests/test_slurm.py), which CI runs too.
@pytest.mark.slow
def test_submitit_local_multirun_of_the_standin(tmp_path: Path) -> None:
    """`-m` with hydra/launcher=local (submitit's executor, the SLURM code path without a cluster)."""
    sweep = tmp_path / "mr"
    run([STANDIN, "-m", f"hydra.searchpath=[file://{CONF}]", "hydra/launcher=local", "seed=0,1", "steps=3",
         f"hydra.sweep.dir={sweep}"])
    seeds = [[o for o in yaml.safe_load((sweep / str(i) / ".hydra" / "overrides.yaml").read_text())
              if o.startswith("seed=")] for i in (0, 1)]
    assert seeds == [["seed=0"], ["seed=1"]]
    m0, m1 = metrics(sweep / "0"), metrics(sweep / "1")
    assert m0["global_step"] == m1["global_step"] == 3 and m0["param_sum"] != m1["param_sum"]
    assert list((sweep / ".submitit").glob("*/*_result.pkl"))


@pytest.mark.slow
def test_two_arm_two_seed_train_sweep_aggregates(tmp_path: Path, tiny_dataset: Path) -> None:
    """`train.py -m +sweep=multi_seed` narrowed to 2 arms x 2 seeds, then analysis=aggregate."""
    sweep = tmp_path / "mr"
    run(["train.py", "-m", "+sweep=multi_seed", "seed=0,1", *tiny_train_args(tiny_dataset, steps=4, every=2),
         f"hydra.sweep.dir={sweep}"], timeout=1800)
    out = run(["analyze.py", "analysis=aggregate", f"dir={sweep}", "hydra.run.dir=" + str(tmp_path / "agg")])
    agg = aggregate(sweep)
    arms = {a.arm: a for a in agg.arms}
    assert set(arms) == {"bc_baseline", "anchor_align"}
    for a in arms.values():
        assert a.seeds == ["0", "1"] and a.metrics["final/train/loss_action"].n == 2
        assert a.metrics["final/train/loss_action"].std is not None
    # BC trains no anchor/align term: its logged loss is the action loss alone
    bc = arms["bc_baseline"].metrics
    assert bc["final/train/loss"].mean == pytest.approx(bc["final/train/loss_action"].mean, rel=1e-6)
    assert "bc_baseline | 2 |" in out.stdout or "bc_baseline (n=2)" in out.stdout
    assert (sweep / "aggregate.md").is_file() and (tmp_path / "agg" / "aggregate.csv").is_file()


@pytest.mark.subprocess
def test_a_multirun_with_the_default_sweep_dir_starts_its_jobs(tmp_path: Path) -> None:
    """The sweeper resolves hydra.sweep.dir before any job, when ${hydra:runtime.cwd} cannot be: the default
    dir (conf/hydra/default.yaml) and the paper grid's must not go through it. A bogus task fails in each job."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, str(REPO / "train.py"), "-m", "seed=0,1", "task=bogus"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=300)
    assert "HydraConfig was not set" not in proc.stderr and "unknown task 'bogus'" in proc.stderr
    (sweep,) = (tmp_path / "outputs" / "bogus" / "multiruns").iterdir()
    assert (sweep / "multirun.yaml").is_file() and (sweep / "0" / ".hydra" / "overrides.yaml").is_file()
    cfg = _compose(["+sweep=paper"])
    assert cfg.hydra.sweep.dir == "outputs/paper/grid"  # no interpolation left for the sweeper to resolve
