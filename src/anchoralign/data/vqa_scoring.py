"""Scoring answers to VQA questions: exact match per question type (what pretraining reports and
what `eval.py benchmark=vqa` and the retention analyses build on; the map of every VQA piece is in
`anchoralign.data.vqa`).

`score_vqa(backbone, corpus, split)` greedily answers every question of a corpus split;
`score_examples(backbone, examples)` any iterable of `VQAExample`s. A prediction is right when it
equals the answer after `normalise_answer` (case, surrounding spaces and final punctuation
ignored). The result, `VQAScore`, holds the accuracy overall, per question type and per held-out
attribute group (questions naming a colour or shape held out of the action demos). The backbone is
anything with `generate(images, questions, max_new_tokens)` (and optionally `generate_packed`, which
answers all questions of a scene on one vision prefix).
"""

from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np
import torch
from tqdm import tqdm

from anchoralign.data.vqa import images_to_tensor, item_field, open_corpus
from anchoralign.sim.tabletop.vocabulary import HELDOUT_COLOURS, HELDOUT_SHAPES, tokenize_words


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

    def accuracy_without(self, qtype: str) -> float | None:
        """Accuracy over every question type but `qtype` (e.g. without captions); None when nothing is left."""
        rest = [(a, n) for t, (a, n) in self.per_type.items() if t != qtype]
        total = sum(n for _, n in rest)
        return sum(a * n for a, n in rest) / total if total else None


def heldout_groups(e: "VQAExample") -> list[str]:
    """Which held-out attribute groups a question belongs to (by the words of question and answer)."""
    words = set(tokenize_words(e.question + " " + e.answer))
    groups = []
    if words & set(HELDOUT_COLOURS):
        groups.append("heldout_colour")
    if words & set(HELDOUT_SHAPES) or words & {s + "s" for s in HELDOUT_SHAPES}:
        groups.append("heldout_shape")
    return groups


def to_example(item: Any, images: torch.Tensor | None = None) -> VQAExample:
    """A corpus item as a VQAExample (uint8 images; pass `images` to share one tensor per scene)."""
    imgs = images if images is not None else images_to_tensor(item_field(item, "images"), as_float=False)
    sid = item.get("scene_id") if isinstance(item, Mapping) else getattr(item, "scene_id", None)
    return VQAExample(imgs, str(item_field(item, "question")), str(item_field(item, "answer")), str(item_field(item, "qtype")),
                      None if sid is None else int(sid))


def _batch_images(buf: Sequence[VQAExample]) -> torch.Tensor:
    imgs = torch.stack([e.images for e in buf])
    return imgs.float().div(255.0) if imgs.dtype == torch.uint8 else imgs.float()


def normalise_answer(text: str) -> str:
    text = text.lower().strip()
    text = re.sub(r"\s+([?.!,])", r"\1", text)
    text = re.sub(r"[.!?,]+$", "", text).strip()
    return re.sub(r"\s+", " ", text)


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
                shared[sid] = images_to_tensor(item_field(item, "images"), as_float=False)
            yield to_example(item, shared.get(sid) if sid is not None else None)

    return score_examples(backbone, items(), split=split, batch_size=batch_size, progress=progress, total=n)
