"""`python eval.py benchmark=vqa [ckpt=PATH]`: a backbone's VQA accuracy in the project's results files.

The scoring itself (exact match per question type) is `anchoralign.data.vqa_scoring`, the corpus
`anchoralign.data.vqa` (whose docstring maps every VQA piece). Here: `vqa_results` turns a score into
the project's `Results` (one cell per question type: `suite: vqa`, `axis: <qtype>`, `level: 0`, and
`summary.accuracy`), `save_vqa_results` writes them (`results.json` / `results.md`; pretraining's
config points its end-of-run scoring here), `load_backbone_for_vqa` reads the shipped tiny VLM, a
backbone folder or a finetuned policy's VLM, and `run_vqa_benchmark(cfg)` is the benchmark.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch

from anchoralign.data.vqa_scoring import VQAScore, score_vqa


def vqa_results(score: VQAScore, checkpoint: str, wall_s: float = 0.0):
    """The score as the project's Results (one cell per question type)."""
    from anchoralign.evaluation.results import Cell, Results

    cells = [Cell(suite="vqa", axis=t, level=0, success_rate=a, episodes=n, successes=int(round(a * n)))
             for t, (a, n) in sorted(score.per_type.items())]
    summary = {"accuracy": score.accuracy, "episodes": score.n, "split": score.split,
               "per_type": {t: a for t, (a, _) in sorted(score.per_type.items())},
               "per_group": {g: {"accuracy": a, "questions": n} for g, (a, n) in sorted(score.per_group.items())},
               "accuracy_without_caption": score.accuracy_without("caption"), "examples": score.examples}
    return Results(benchmark="vqa", checkpoint=checkpoint, episodes_per_cell=0, cells=cells, summary=summary,
                   wall_s=wall_s)


def save_vqa_results(score: VQAScore, out_dir: str | Path, checkpoint: str, wall_s: float = 0.0):
    """Write the score's results.json / results.md into out_dir; returns the Results."""
    res = vqa_results(score, checkpoint=checkpoint, wall_s=wall_s)
    res.save(out_dir)
    return res


def load_backbone_for_vqa(ckpt: str | Path | None):
    """The shipped tiny VLM (ckpt None), a self-contained backbone folder (config.json +
    model.safetensors + tokenizer/), or a policy's finetuned VLM (an export/ folder or a .ckpt)."""
    from anchoralign.models.backbones.tiny import load_tiny_vlm

    if ckpt in (None, "", "null", "tiny_vlm", "shipped"):
        return load_tiny_vlm(), "assets/tiny_vlm"
    p = Path(ckpt)
    if not p.exists():
        raise FileNotFoundError(f"ckpt={p} does not exist")
    for cand in (p, p / "backbone", p / "export" / "backbone"):
        if (cand / "model.safetensors").exists() and (cand / "config.json").exists():
            from anchoralign.models.backbones.prismatic import PrismaticBackbone

            return PrismaticBackbone.from_pretrained(cand), str(cand)
    from anchoralign.models.artefact import is_policy_path, load_policy

    if not is_policy_path(p):
        raise ValueError(f"ckpt={p} is not a backbone folder (config.json + model.safetensors + tokenizer/) nor a "
                         "policy (an export/ folder or a Lightning .ckpt of a train.py run)")
    # A finetuned policy through the one policy loader: its VLM as finetuned (LoRA adapters on).
    policy = load_policy(p).policy
    if not hasattr(policy, "backbone"):
        raise ValueError(f"ckpt={p} is a policy without a VLM ({type(policy).__name__}, +experiment=cnn_baseline): "
                         "it answers no questions; benchmark=vqa scores a VLM or a VLA policy")
    return policy.backbone.eval(), str(p)


def evaluate_backbone(backbone, corpus: Any, out_dir: str | Path, split: str = "heldout", checkpoint: str = "",
                      batch_size: int = 64, max_items: int | None = None, progress: bool = True):
    """Score a backbone module and write results.json / results.md into out_dir; returns Results."""
    t0 = time.perf_counter()
    score = score_vqa(backbone, corpus, split, batch_size=batch_size, max_items=max_items, progress=progress)
    return save_vqa_results(score, out_dir, checkpoint=checkpoint, wall_s=time.perf_counter() - t0)


def run_vqa_benchmark(cfg) -> dict:
    """`python eval.py benchmark=vqa [ckpt=PATH]`: returns {"accuracy", "per_type", "out_dir"}."""
    from anchoralign.paths import resolve_path, run_dir

    bench = cfg.benchmark
    corpus = resolve_path(bench.corpus_dir)
    if not corpus.exists() and int(bench.get("generate_scenes") or 0) > 0:
        # a fresh clone: render an evaluation corpus from a seed pretraining does not use (its corpus_seed is 0)
        from anchoralign.data.vqa import collect_vqa

        print(f"[vqa] {corpus} is missing: rendering {bench.generate_scenes} scenes (seed {bench.generate_seed}) into it")
        collect_vqa(n_scenes=int(bench.generate_scenes), out=corpus, seed=int(bench.generate_seed),
                    image_size=int(bench.generate_image_size), heldout_fraction=0.5)
    from omegaconf import OmegaConf

    ckpt = None if (OmegaConf.is_config(cfg) and OmegaConf.is_missing(cfg, "ckpt")) else cfg.get("ckpt")
    backbone, name = load_backbone_for_vqa(ckpt)
    torch.manual_seed(int(cfg.get("seed") or 0))
    out_dir = run_dir(cfg, "outputs/eval/manual", prefer_hydra=True) / "eval" / "vqa"
    res = evaluate_backbone(backbone, corpus, out_dir, split=bench.split, checkpoint=name,
                            batch_size=int(bench.batch_size), max_items=bench.get("max_items"))
    print(res.to_markdown())
    return {"accuracy": res.summary["accuracy"], "per_type": res.summary["per_type"], "out_dir": str(out_dir)}
