"""VQA data for co-training: the embedded corpus's train split, or any LLaVA-style corpus.

Formats (`format`):
- `anchoralign`: a corpus folder of `data/vqa.py` (meta.json + parquet); only its `train` split may be
  used: the `heldout` split is what VQA retention scores, and co-training on it would score memory.
- `llava`: one JSON file, a list of records as LLaVA's instruction data (and the usual conversions of
  GQA / VSR / COCO captions) have them:
      {"image": "relative/or/absolute.jpg", "conversations": [{"from": "human", "value": "<image>\\nQ"},
                                                                {"from": "gpt", "value": "A"}, ...]}
  Every human turn followed by a gpt turn is one (question, answer) item; "<image>" markers are
  dropped. Image paths are relative to `image_root` (default: the JSON file's folder).
- `auto`: a folder is `anchoralign`, a .json file is `llava`.

Camera slots: the backbone reads a fixed number of cameras per sample (2 for the embedded world). A
LLaVA image fills every slot, so the prefix keeps its layout and each slot sees a natural image (a
blank slot would be an input the VLM never saw in pretraining).

Every item's images are opened once when the source is built, so a missing, empty or unreadable
corpus fails before training, naming the file.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

FORMATS = ("auto", "anchoralign", "llava")
IMAGE_TAG = re.compile(r"<image>\s*")


@dataclass
class VQABatch:
    images: torch.Tensor  # [B, N_cam, 3, H, W] float in [0, 1]
    questions: list[str]
    answers: list[str]

    def __len__(self) -> int:
        return len(self.questions)

    def to(self, device) -> "VQABatch":
        return VQABatch(self.images.to(device, non_blocking=True), self.questions, self.answers)


def _chw(img: np.ndarray, size: int) -> torch.Tensor:
    """uint8 HWC -> uint8 [3, size, size] (kept as uint8: a 25K-image corpus stays ~300 MB at 64 px)."""
    from anchoralign.data.transforms import to_float_chw

    return to_float_chw({"x": img}, ("x",), size)[0].mul_(255).round_().to(torch.uint8)


class CotrainVQASource:
    """(question, answer, images) items of one corpus; `sample(n, rng)` draws a `VQABatch`."""

    def __init__(self, corpus: str | Path, num_cameras: int, image_size: int, format: str = "auto",
                 split: str = "train", image_root: str | Path | None = None, max_items: int | None = None):
        if format not in FORMATS:
            raise ValueError(f"cotrain.format must be one of {FORMATS}, got {format!r}")
        self.path = Path(corpus).expanduser()
        if not self.path.exists():
            raise FileNotFoundError(f"VQA co-training corpus {self.path} does not exist; give cotrain.corpus=PATH "
                                    "(a corpus folder of `python collect.py kind=vqa`, or a LLaVA-style .json)")
        if format == "auto":
            format = "anchoralign" if self.path.is_dir() else "llava"
        self.format = format
        self.num_cameras, self.image_size = int(num_cameras), int(image_size)
        if format == "anchoralign":
            self._load_anchoralign(split)
        else:
            self._load_llava(Path(image_root).expanduser() if image_root else self.path.parent)
        if max_items is not None:
            self.items = self.items[: int(max_items)]
        if not self.items:
            raise ValueError(f"VQA co-training corpus {self.describe()} has no (question, answer) items; "
                             "give a corpus with at least one")

    def describe(self) -> str:
        return f"{self.path} ({self.format}{', split ' + self.split if self.format == 'anchoralign' else ''})"

    # --- the embedded corpus ------------------------------------------------------------------------
    def _load_anchoralign(self, split: str) -> None:
        from anchoralign.data.vqa import CAMERAS, SCENES_FILE, VQACorpus

        if split != "train":
            raise ValueError(f"cotrain.split={split!r}: co-training reads only the corpus's 'train' split "
                             "(the 'heldout' split is what VQA retention scores)")
        if self.num_cameras != len(CAMERAS):
            raise ValueError(f"the embedded VQA corpus has {len(CAMERAS)} cameras per scene, the backbone reads "
                             f"{self.num_cameras}; use a LLaVA-style corpus (its image fills every slot)")
        self.split = split
        corpus = VQACorpus(self.path, split)
        self.images: dict[int, torch.Tensor] = {}
        for sid in corpus.scene_ids:
            try:
                frames = corpus.images(sid)
            except ValueError as e:
                raise ValueError(f"{self.path / SCENES_FILE}: scene {sid}: its images do not decode ({e}); "
                                 f"re-render the corpus with `python collect.py kind=vqa out={self.path} overwrite=true`") from e
            self.images[sid] = torch.stack([_chw(frames[c], self.image_size) for c in CAMERAS])
        self.items = [(it.question, it.answer, it.scene_id) for it in corpus]

    # --- LLaVA-style JSON ---------------------------------------------------------------------------
    def _load_llava(self, image_root: Path) -> None:
        from PIL import Image

        self.split = "all"
        try:
            records = json.loads(self.path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{self.path}: not a readable LLaVA-style JSON file ({e})") from e
        if not isinstance(records, list):
            raise ValueError(f"{self.path}: a LLaVA-style corpus is a JSON list of records, got {type(records).__name__}")
        self.images, self.items = {}, []
        paths: dict[str, int] = {}
        for n, rec in enumerate(records):
            if not isinstance(rec, dict) or "image" not in rec or not isinstance(rec.get("conversations"), list):
                raise ValueError(f"{self.path}: record {n} lacks 'image' or a 'conversations' list "
                                 "(LLaVA format: {\"image\": ..., \"conversations\": [{\"from\", \"value\"}, ...]})")
            img_path = Path(rec["image"])
            img_path = img_path if img_path.is_absolute() else image_root / img_path
            key = str(img_path)
            if key not in paths:
                try:
                    with Image.open(img_path) as im:
                        arr = np.array(im.convert("RGB"))  # a writable copy (torch.from_numpy downstream)
                except (OSError, ValueError) as e:
                    raise ValueError(f"{self.path}: record {n}: image {img_path} does not open ({e})") from e
                paths[key] = len(paths)
                self.images[paths[key]] = _chw(arr, self.image_size).unsqueeze(0)  # one slot, expanded in batch()
            turns = rec["conversations"]
            for a, b in zip(turns, turns[1:]):
                if a.get("from") == "human" and b.get("from") == "gpt":
                    q = IMAGE_TAG.sub("", str(a.get("value", ""))).strip()
                    ans = str(b.get("value", "")).strip()
                    if q and ans:
                        self.items.append((q, ans, paths[key]))

    # --- sampling -----------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.items)

    def batch(self, indices: Sequence[int]) -> VQABatch:
        picked = [self.items[int(i)] for i in indices]
        imgs = torch.stack([self.images[k].expand(self.num_cameras, -1, -1, -1) for _, _, k in picked])
        return VQABatch(images=imgs.float().div_(255.0),
                        questions=[q for q, _, _ in picked], answers=[a for _, a, _ in picked])

    def sample(self, n: int, rng: np.random.Generator) -> VQABatch:
        """n items drawn without replacement (with replacement when the corpus is smaller than n)."""
        return self.batch(rng.choice(len(self.items), size=int(n), replace=len(self.items) < int(n)))
