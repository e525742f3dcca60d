"""Pretraining throughput of the tiny VLM on this machine, by process and thread count (prints a table).

    python -m anchoralign.benchmarks.pretrain_speed [--corpus data/vqa] [--steps 60] [--stage vqa|towers]
        [--arms 1x1,1x2,ddp2x1] [--repeats 1]

Each arm runs `train.py +experiment=pretrain_vlm` for --steps steps in a fresh run directory and reads
its metrics.json: the median seconds per training step (its first steps and the validation passes left
out: `train_step_s`) and the scenes a step takes. `--stage vqa` continues from the shipped asset with the
next-token loss (the stage that takes most of a rebuild); `--stage towers` trains the vision side alone
from random weights. Arms:

- `1x1`: one process on one torch thread (`trainer=default`);
- `1x2`: one process on two torch threads;
- `ddp2x1`: `trainer=ddp_cpu` (the recipe), two processes on one thread each, each taking `scenes_per_batch` scenes
  of its half of the corpus a step (a step then takes twice the scenes).

The arms run one after another in the order given, `--repeats` rounds of all of them, so that load on
the machine falls on every arm alike. Without --corpus a small corpus is rendered first (`--scenes`).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

from anchoralign.benchmarks import parse_arms

ARMS = {  # name: (extra overrides, torch threads per process); the processes are read back from metrics.json
    "1x1": (["trainer=default"], 1),
    "1x2": (["trainer=default", "pretrain.num_threads=2"], 2),
    "ddp2x1": (["trainer=ddp_cpu"], 1),
}


def _train_script(path: str) -> Path:
    """The repository's train.py (the arms run the command users type; a wheel does not ship it)."""
    script = Path(path).expanduser().resolve()
    if not script.is_file():
        raise SystemExit(f"--train-script {path}: no such file; run this benchmark from the top of a checkout of the "
                         "repository, where train.py is, or pass --train-script PATH/train.py")
    return script


def _corpus(path: str | None, scenes: int, tmp: Path) -> tuple[Path, int]:
    """(corpus folder, its scene count); renders `scenes` scenes at 128 px when no folder is given."""
    if path is not None:
        meta = Path(path) / "meta.json"
        if not meta.is_file():
            raise SystemExit(f"--corpus {path}: no meta.json there; render one with `python collect.py kind=vqa out={path}`")
        return Path(path), int(json.loads(meta.read_text())["n_scenes"])
    from anchoralign.data.vqa import collect_vqa

    out = tmp / "vqa"
    print(f"rendering a {scenes}-scene corpus into {out}", flush=True)
    collect_vqa(n_scenes=scenes, out=out, seed=3, image_size=128, heldout_fraction=0.1, progress=False)
    return out, scenes


def run_arm(name: str, corpus: Path, n_scenes: int, steps: int, stage: str, run_dir: Path, script: Path) -> dict:
    extra, threads = ARMS[name]
    if stage == "vqa":
        from anchoralign.models.backbones.tiny import tiny_vlm_asset_dir

        stage_args = [f"pretrain.init_from={tiny_vlm_asset_dir()}", "pretrain.tower_steps=0", "pretrain.warmup_steps=5"]
    else:  # the towers' stage from random weights (the last step is the LM's first: max_steps > tower_steps)
        stage_args = [f"pretrain.tower_steps={steps - 1}"]
    args = [sys.executable, str(script), "+experiment=pretrain_vlm", *extra, *stage_args,
            f"hydra.run.dir={run_dir}", f"pretrain.corpus_dir={corpus}", f"pretrain.n_scenes={n_scenes}",
            f"trainer.max_steps={steps}", "trainer.limit_val_batches=1", "pretrain.val_generate_items=8",
            "pretrain.max_eval_questions=32", "pretrain.progress=false", "callbacks.progress_bar=null", "logger=none",
            "pretrain.max_time_min=null"]
    env = {**os.environ, "MUJOCO_GL": "osmesa", "PYOPENGL_PLATFORM": "osmesa", "TOKENIZERS_PARALLELISM": "false"}
    r = subprocess.run(args, env=env, capture_output=True, text=True)
    if r.returncode != 0:
        raise SystemExit(f"arm {name} failed ({r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-4000:]}")
    m = json.loads((run_dir / "metrics.json").read_text())
    per_step = m["train_step_s"]["vqa" if stage == "vqa" else "towers"]
    return {"arm": name, "processes": m["processes"], "threads": threads, "scenes_per_step": m["scenes_per_step"],
            "s_per_step": per_step, "scenes_per_s": m["scenes_per_step"] / per_step}


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", default=None, help="a VQA corpus folder (collect.py kind=vqa); default: render --scenes")
    p.add_argument("--scenes", type=int, default=400)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--stage", choices=("vqa", "towers"), default="vqa")
    p.add_argument("--arms", default=",".join(ARMS))
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--train-script", default="train.py", help="the repository's train.py (default: in the working directory)")
    a = p.parse_args(argv)
    arms = parse_arms(a.arms, list(ARMS))
    if a.steps < 12:
        raise SystemExit(f"--steps {a.steps}: at least 12 (the first 5 steps of a stage are start-up and left out)")
    script = _train_script(a.train_script)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="pretrain_speed_") as tmp:
        corpus, n = _corpus(a.corpus, a.scenes, Path(tmp))
        for rep in range(a.repeats):
            for name in arms:
                print(f"[{rep + 1}/{a.repeats}] {name}", flush=True)
                rows.append(run_arm(name, corpus, n, a.steps, a.stage, Path(tmp) / f"{name}_{rep}", script))
    base = rows[0]["scenes_per_s"]
    print(f"\ntiny VLM pretraining, stage {a.stage}, {a.steps} steps per arm, {os.cpu_count()} CPUs, corpus {corpus}")
    print(f"{'arm':<8} {'processes':>9} {'threads':>7} {'scenes/step':>11} {'s/step':>8} {'scenes/s':>9} {'vs first':>8}")
    for r in rows:
        print(f"{r['arm']:<8} {r['processes']:>9} {r['threads']:>7} {r['scenes_per_step']:>11} {r['s_per_step']:>8.3f} "
              f"{r['scenes_per_s']:>9.2f} {r['scenes_per_s'] / base:>7.2f}x")
    return rows


if __name__ == "__main__":
    main()
