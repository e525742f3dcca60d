"""The evaluation `train.py` runs after training (`eval_at_end`), configured by train.yaml's `eval` node.

Training sits below evaluation (docs/design.md §1), so `training/train_policy.py` does not import
this module: the `eval` node names it by `_target_` and the run instantiates it before any data is
collected (the benchmark and its simulator package are checked then, not after an hour of
training) and calls it with the finished run, as it calls the `after_train` jobs
(sweeps/paper.yaml). The rollout settings are conf/rollout/, shared with `eval.py`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from anchoralign.models.rollout import VLARolloutPolicy, load_rollout_policy
from anchoralign.training.train_policy import TrainedRun

from .benchmarks import load_benchmark
from .runner import evaluate


@dataclass
class EvaluateAfterTraining:
    """Rolls the trained policy out on `benchmark`; returns the `eval` block of metrics.json."""

    benchmark: str
    episodes: int | None = None
    workers: int = 2
    replan_every: int | None = None
    max_steps: int | None = None
    videos_per_cell: int = 2
    seed: int | None = None
    progress: bool = True

    def __post_init__(self):
        if int(self.workers) < 1:
            raise ValueError(f"eval.workers must be >= 1, got {self.workers}")
        if int(self.videos_per_cell) < 0:
            raise ValueError(f"eval.videos_per_cell must be >= 0, got {self.videos_per_cell}")
        spec = load_benchmark(self.benchmark, self.episodes)  # unknown name, bad episodes: fail now
        spec.check_requirements()  # e.g. benchmark=libero without the libero package: fail before training

    def __call__(self, run: TrainedRun) -> dict[str, Any]:
        if int(self.workers) > 1:
            # Workers load the export themselves (a path pickles; a model need not).
            target: Any = ExportFactory(str(run.export_dir))
        else:
            target = VLARolloutPolicy(run.policy, run.norm_stats, run.meta, name=str(run.export_dir))
        run.policy.eval()
        res = evaluate(target, self.benchmark, episodes=self.episodes, workers=int(self.workers),
                       out_dir=run.out_dir / "eval" / str(self.benchmark), logger=run.logger,
                       replan_every=self.replan_every, videos_per_cell=int(self.videos_per_cell), seed=self.seed,
                       max_steps=self.max_steps, checkpoint_name=str(run.export_dir), global_step=run.global_step,
                       progress=bool(self.progress))
        s = res.summary
        return {"benchmark": str(self.benchmark), "success_rate": s.get("pooled"), "episodes": s.get("episodes"),
                "replan_every": self.replan_every, "summary": s}


class ExportFactory:
    """Picklable `factory(env) -> RolloutPolicy` that loads the export in each eval worker."""

    def __init__(self, path: str):
        self.path = self.name = path

    def __call__(self, env):
        return load_rollout_policy(self.path)
