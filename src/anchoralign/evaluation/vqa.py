"""VQA scoring of a backbone on the embedded world's corpus (how forgetting is measured).

`score_vqa(backbone, corpus, split)` greedily answers every question of the split and scores exact
matches (case and surrounding spaces/punctuation ignored) per question type. `run_vqa_benchmark(cfg)`
is `python eval.py benchmark=vqa [ckpt=PATH]`: it writes `results.json` / `results.md` with one cell
per question type (`suite: vqa`, `axis: <qtype>`, `level: 0`) and `summary.accuracy`.
"""

from __future__ import annotations

import re
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from anchoralign.data.schema import CAMERAS


# Answers are one or two words; captions are sentences naming up to seven objects.
MAX_NEW_TOKENS = {"caption": 48}
DEFAULT_MAX_NEW_TOKENS = 6


@dataclass
class VQAExample:
    images: torch.Tensor  # [N_cam, 3, H, W] uint8, or float in [0, 1]
    question: str
    answer: str
    qtype: str
    group: int | None = None  # questions of one scene share a group (and their images)


@dataclass
class VQAScore:
    split: str
    accuracy: float
    n: int
    per_type: dict[str, tuple[float, int]]  # qtype -> (accuracy, count)
    examples: list[dict[str, str]] = field(default_factory=list)  # a few (question, answer, prediction)
    # questions naming a colour / shape held out of the action demos (the "pink mug" test)
    per_group: dict[str, tuple[float, int]] = field(default_factory=dict)

    def table(self) -> str:
        rows = [f"{'type':<24} {'acc':>7} {'n':>6}"]
        rows += [f"{t:<24} {a:>7.1%} {n:>6}" for t, (a, n) in sorted(self.per_type.items())]
        rows.append(f"{'overall':<24} {self.accuracy:>7.1%} {self.n:>6}")
        rows += [f"{'  ' + g:<24} {a:>7.1%} {n:>6}" for g, (a, n) in sorted(self.per_group.items())]
        return "\n".join(rows)


def heldout_groups(e: "VQAExample") -> list[str]:
    """Which held-out attribute groups a question belongs to (by the words of question and answer)."""
    from anchoralign.sim.tabletop.vocabulary import HELDOUT_COLOURS, HELDOUT_SHAPES, tokenize_words

    words = set(tokenize_words(e.question + " " + e.answer))
    groups = []
    if words & set(HELDOUT_COLOURS):
        groups.append("heldout_colour")
    if words & set(HELDOUT_SHAPES) or words & {s + "s" for s in HELDOUT_SHAPES}:
        groups.append("heldout_shape")
    return groups


def _get(item: Any, name: str):
    if isinstance(item, Mapping):
        return item[name]
    return getattr(item, name)


def images_to_tensor(images: Any, as_float: bool = True) -> torch.Tensor:
    """Corpus images (per camera, uint8 HWC; a dict keyed by camera, a sequence, or an array
    [N, H, W, 3]) -> [N, 3, H, W] (float in [0, 1], or uint8 with as_float=False), cameras in the
    project order."""
    if isinstance(images, Mapping):
        missing = [c for c in CAMERAS if c not in images]
        if missing:
            raise ValueError(f"VQA item images lack camera(s) {missing}; has {sorted(images)}")
        images = [images[c] for c in CAMERAS]
    arr = np.stack([np.asarray(i) for i in images]) if not isinstance(images, (np.ndarray, torch.Tensor)) else images
    t = torch.as_tensor(np.asarray(arr))
    if t.dim() != 4:
        raise ValueError(f"VQA item images must be [N_cam, H, W, 3]; got shape {tuple(t.shape)}")
    if t.shape[-1] == 3:
        t = t.permute(0, 3, 1, 2)
    if not as_float:
        return t.contiguous() if t.dtype == torch.uint8 else (t.float().clamp(0, 1) * 255).round().to(torch.uint8)
    return t.float().div(255.0) if t.dtype == torch.uint8 else t.float()


def to_example(item: Any, images: torch.Tensor | None = None) -> VQAExample:
    """A corpus item as a VQAExample (uint8 images; pass `images` to share one tensor per scene)."""
    imgs = images if images is not None else images_to_tensor(_get(item, "images"), as_float=False)
    sid = item.get("scene_id") if isinstance(item, Mapping) else getattr(item, "scene_id", None)
    return VQAExample(imgs, str(_get(item, "question")), str(_get(item, "answer")), str(_get(item, "qtype")),
                      None if sid is None else int(sid))


def _batch_images(buf: Sequence[VQAExample]) -> torch.Tensor:
    imgs = torch.stack([e.images for e in buf])
    return imgs.float().div(255.0) if imgs.dtype == torch.uint8 else imgs.float()


def normalise_answer(text: str) -> str:
    text = text.lower().strip()
    text = re.sub(r"\s+([?.!,])", r"\1", text)
    text = re.sub(r"[.!?,]+$", "", text).strip()
    return re.sub(r"\s+", " ", text)


def open_corpus(corpus: Any, split: str):
    """A corpus object, or a path opened with `anchoralign.data.vqa.VQACorpus(path, split)`."""
    if isinstance(corpus, (str, Path)):
        path = Path(corpus)
        if not path.exists():
            raise FileNotFoundError(f"VQA corpus {path} does not exist; build it with `python collect.py kind=vqa out={path}`")
        from anchoralign.data.vqa import VQACorpus

        return VQACorpus(path, split)
    return corpus


def score_examples(backbone, examples: Iterable[VQAExample], split: str = "", batch_size: int = 64,
                   max_new_tokens: int | None = None, progress: bool = True, total: int | None = None) -> VQAScore:
    """Exact-match accuracy of greedy answers (`MAX_NEW_TOKENS` per type unless max_new_tokens is given).

    With a backbone that has `generate_packed` and examples that carry their scene (`group`), all
    questions of a scene share one vision prefix; otherwise examples are batched by question type so
    that short answers do not wait for long captions."""
    examples = list(examples)
    if not examples:
        raise ValueError(f"VQA split {split!r} has no questions")
    hits: dict[str, list[int]] = defaultdict(list)
    group_hits: dict[str, list[int]] = defaultdict(list)
    shown: list[dict[str, str]] = []
    was_training = backbone.training
    backbone.eval()
    device = next(backbone.parameters()).device
    bar = tqdm(total=len(examples), desc=f"vqa {split}", disable=not progress, leave=False)

    def record(buf: Sequence[VQAExample], preds: Sequence[str]) -> None:
        for e, p in zip(buf, preds):
            ok = normalise_answer(p) == normalise_answer(e.answer)
            hits[e.qtype].append(int(ok))
            for g in heldout_groups(e):
                group_hits[g].append(int(ok))
            if not ok and sum(x["qtype"] == e.qtype for x in shown) < 2:
                shown.append({"qtype": e.qtype, "question": e.question, "answer": e.answer, "prediction": p})
        bar.update(len(buf))

    def budget(e: VQAExample) -> int:
        return max_new_tokens or MAX_NEW_TOKENS.get(e.qtype, DEFAULT_MAX_NEW_TOKENS)

    try:
        if hasattr(backbone, "generate_packed") and all(e.group is not None for e in examples):
            # one vision prefix per scene, shared by all its questions
            scenes: dict[int, list[VQAExample]] = defaultdict(list)
            for e in examples:
                scenes[e.group].append(e)
            chunk: list[list[VQAExample]] = []
            groups = list(scenes.values())
            for i, g in enumerate(groups):
                chunk.append(g)
                if sum(len(c) for c in chunk) >= batch_size or i == len(groups) - 1:
                    imgs = _batch_images([c[0] for c in chunk]).to(device)
                    preds = backbone.generate_packed(imgs, [[e.question for e in c] for c in chunk],
                                                     [[budget(e) for e in c] for c in chunk])
                    for c, p in zip(chunk, preds):
                        record(c, p)
                    chunk = []
        else:
            by_type: dict[str, list[VQAExample]] = defaultdict(list)
            for e in examples:
                by_type[e.qtype].append(e)
            for qtype in sorted(by_type):
                group = by_type[qtype]
                for k in range(0, len(group), batch_size):
                    buf = group[k : k + batch_size]
                    preds = backbone.generate(_batch_images(buf).to(device), [e.question for e in buf],
                                              max_new_tokens=budget(buf[0]))
                    record(buf, preds)
    finally:
        bar.close()
        backbone.train(was_training)
    n = sum(len(v) for v in hits.values())
    per_type = {t: (float(np.mean(v)), len(v)) for t, v in hits.items()}
    overall = sum(sum(v) for v in hits.values()) / n
    per_group = {g: (float(np.mean(v)), len(v)) for g, v in group_hits.items()}
    return VQAScore(split=split, accuracy=float(overall), n=n, per_type=per_type, examples=shown, per_group=per_group)


def score_vqa(backbone, corpus: Any, split: str = "heldout", batch_size: int = 64, max_items: int | None = None,
              progress: bool = True) -> VQAScore:
    """Per-type and overall exact-match accuracy of `backbone.generate` on one split of the corpus."""
    data = open_corpus(corpus, split)
    n = len(data) if hasattr(data, "__len__") else None
    if max_items is not None and n is not None:
        n = min(n, max_items)

    def items():
        shared: dict[int, torch.Tensor] = {}  # one image tensor per scene
        for i, item in enumerate(data):
            if max_items is not None and i >= max_items:
                return
            sid = getattr(item, "scene_id", None)
            if sid is not None and sid not in shared:
                shared[sid] = images_to_tensor(_get(item, "images"), as_float=False)
            yield to_example(item, shared.get(sid) if sid is not None else None)

    return score_examples(backbone, items(), split=split, batch_size=batch_size, progress=progress, total=n)


def vqa_results(score: VQAScore, checkpoint: str, wall_s: float = 0.0):
    """The score as the project's Results (one cell per question type)."""
    from anchoralign.evaluation.results import Cell, Results

    cells = [Cell(suite="vqa", axis=t, level=0, success_rate=a, episodes=n, successes=int(round(a * n)))
             for t, (a, n) in sorted(score.per_type.items())]
    summary = {"accuracy": score.accuracy, "episodes": score.n, "split": score.split,
               "per_type": {t: a for t, (a, _) in sorted(score.per_type.items())},
               "per_group": {g: {"accuracy": a, "questions": n} for g, (a, n) in sorted(score.per_group.items())},
               "accuracy_without_caption": _accuracy_without(score, "caption"), "examples": score.examples}
    return Results(benchmark="vqa", checkpoint=checkpoint, episodes_per_cell=0, cells=cells, summary=summary,
                   wall_s=wall_s)


def _accuracy_without(score: VQAScore, qtype: str) -> float | None:
    rest = [(a, n) for t, (a, n) in score.per_type.items() if t != qtype]
    total = sum(n for _, n in rest)
    return sum(a * n for a, n in rest) / total if total else None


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
    return load_policy(p).policy.backbone.eval(), str(p)


def evaluate_backbone(backbone, corpus: Any, out_dir: str | Path, split: str = "heldout", checkpoint: str = "",
                      batch_size: int = 64, max_items: int | None = None, progress: bool = True):
    """Score a backbone module and write results.json / results.md into out_dir; returns Results."""
    t0 = time.perf_counter()
    score = score_vqa(backbone, corpus, split, batch_size=batch_size, max_items=max_items, progress=progress)
    res = vqa_results(score, checkpoint=checkpoint, wall_s=time.perf_counter() - t0)
    res.save(out_dir)
    return res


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
