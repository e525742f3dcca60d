"""The VQA/caption corpus of the embedded world: file format, writer, reader.

VQA in this package, one home per piece (lowest floor first):
  sim/tabletop/vqa.py          the questions: templates, answers, captions, scene sampling (`scene_questions`)
  data/vqa.py                  the corpus: this file (format, `collect_vqa`, `VQACorpus`, `open_corpus`,
                               `images_to_tensor`); `python collect.py kind=vqa` writes one
  data/vqa_scoring.py          scoring answers: `VQAExample`, `VQAScore`, `score_examples`, `score_vqa`
  data/vqa_patches.py          the dense per-patch / per-object vision targets of a scene (pretraining)
  data/vqa_cotrain.py          VQA batches for co-training a policy (this corpus or LLaVA-style JSON);
                               training/cotrain.py builds them from the config
  training/pretrain_vlm.py     pretraining the tiny VLM on the corpus (`+experiment=pretrain_vlm`)
  evaluation/vqa.py            `eval.py benchmark=vqa`: a score as the project's results files
  analysis/vqa_retention.py    VQA accuracy along finetuning (callback and after-the-fact curve)

On disk (a folder):
  meta.json       {"format": "anchoralign-vqa", "version": 3, "image_size", "cameras", "seed",
                   "heldout_fraction", "n_scenes", "n_items", "splits": {split: {"scenes", "items"}},
                   "qtypes": {qtype: items}, "answers": {qtype: {answer: items}}, "words": [...]}
  scenes.parquet  one row per rendered scene: scene_id int32, split string, front binary (PNG),
                  wrist binary (PNG), front_seg / wrist_seg binary (grayscale PNG of per-pixel instance
                  labels, `sim.tabletop.env` SEG_* convention; version >= 2), scene string
                  (SceneSpec.to_dict() as JSON, plus "eef_pos": the gripper's world position in
                  metres, version >= 3)
  qa.parquet      one row per question: scene_id int32, split string, question string,
                  answer string, qtype string
Images are stored once per scene (every question of a scene shares them), uint8 RGB, upright.
Splits are by scene: "train" and "heldout" (no held-out scene is seen in training).
Texts tokenise into `anchoralign.sim.tabletop.world_words()` (meta.json "words").

`collect_vqa` writes into `<out>.partial` and renames at the end, so an interrupted run never
leaves a folder that looks complete.
"""

from __future__ import annotations

import json
import shutil
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from anchoralign.data.schema import CAMERAS  # the corpus stores the project's cameras, in its order

FORMAT = "anchoralign-vqa"
VERSION = 3  # 2: per-pixel instance labels (front_seg, wrist_seg); 3: the gripper's position per scene
SEG_COLUMNS = tuple(f"{c}_seg" for c in CAMERAS)
SPLITS = ("train", "heldout")
META_FILE, SCENES_FILE, QA_FILE = "meta.json", "scenes.parquet", "qa.parquet"


@dataclass
class VQAItem:
    images: dict[str, np.ndarray]  # camera -> uint8 [H, W, 3]
    question: str
    answer: str
    qtype: str
    scene_id: int
    split: str


@dataclass
class VQASummary:
    out: str
    n_scenes: int
    n_items: int
    splits: dict[str, dict[str, int]]
    qtypes: dict[str, int]
    wall_time_s: float
    seconds_per_1000_scenes: float
    image_size: int
    seed: int
    extra: dict = field(default_factory=dict)


def encode_png(img: np.ndarray) -> bytes:
    """RGB [H, W, 3] or single-channel [H, W] uint8 -> PNG bytes."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img[..., ::-1] if img.ndim == 3 else img))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_png(data: bytes, gray: bool = False) -> np.ndarray:
    import cv2

    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED if gray else cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError("corrupt PNG bytes in the VQA corpus")
    return img if gray else np.ascontiguousarray(img[..., ::-1])


def _prepare_out(out: str | Path, overwrite: bool) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise FileExistsError(f"out={path} is a file; give a folder path")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise FileExistsError(f"out={path} exists and is not empty; pass overwrite=true to replace it or choose another out")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise PermissionError(f"cannot create the parent of out={path}: {e}; choose a writable out") from e
    return path


# One VQA-rendering process's env (collect_vqa with workers > 1): built once per process by _vqa_worker_init.
_VQA_WORKER: dict[str, Any] = {}


def _vqa_env(image_size: int):
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    return TabletopEnv(TabletopConfig(image_size=int(image_size), n_objects=(2, 7), max_objects=8, cameras=CAMERAS))


def _render_vqa_scene(env, i: int, seed: int, split: str, per_scene: dict[str, int] | None) -> tuple[dict, list[tuple]]:
    """Scene `i` of a corpus: (its row of scenes.parquet, its (question, answer, qtype) triples). Everything it
    draws comes from the generator seeded [seed, i], so a scene is the same whichever process renders it."""
    from anchoralign.sim.tabletop.vqa import sample_vqa_scene, scene_questions

    rng = np.random.default_rng([seed, i])
    scene = sample_vqa_scene(rng)
    obs = env.reset(i, scene=scene)
    seg = env.render_segmentation()
    row = {"scene_id": i, "split": split, "scene": json.dumps({**scene.to_dict(), "eef_pos": [float(v) for v in env.eef_pos]})}
    for cam, col in zip(CAMERAS, SEG_COLUMNS):
        row[cam], row[col] = encode_png(obs.images[cam]), encode_png(seg[cam])
    return row, [(q.question, q.answer, q.qtype) for q in scene_questions(scene, env.eef_pos, rng, per_scene)]


def _vqa_worker_init(image_size: int) -> None:
    _VQA_WORKER["env"] = _vqa_env(image_size)


def _vqa_worker_render(job: tuple[list[int], int, list[str], dict | None]) -> list[tuple[dict, list[tuple]]]:
    ids, seed, splits, per_scene = job
    return [_render_vqa_scene(_VQA_WORKER["env"], i, seed, sp, per_scene) for i, sp in zip(ids, splits)]


def collect_vqa(
    n_scenes: int,
    out: str | Path,
    seed: int = 0,
    image_size: int = 64,
    heldout_fraction: float = 0.1,
    overwrite: bool = False,
    progress: bool = True,
    per_scene: dict[str, int] | None = None,
    workers: int = 1,
) -> VQASummary:
    """Render `n_scenes` VQA scenes (front + wrist) and write the corpus folder `out`. With `workers` > 1,
    that many spawned processes render blocks of scenes (each its own OSMesa context) and this one writes
    them in scene order: the same scenes, images and questions as one process writes (meta.json's wall
    time and worker count aside)."""
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    from anchoralign.sim.tabletop import world_words
    from anchoralign.sim.tabletop.vqa import QTYPES

    if isinstance(n_scenes, bool) or int(n_scenes) != n_scenes or n_scenes <= 0:
        raise ValueError(f"n_scenes must be a positive integer, got {n_scenes!r}")
    if not 0.0 <= float(heldout_fraction) < 1.0:
        raise ValueError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
    if isinstance(workers, bool) or int(workers) != workers or workers < 1:
        raise ValueError(f"workers must be a positive integer, got {workers!r}")
    n_scenes, seed, workers = int(n_scenes), int(seed), min(int(workers), int(n_scenes))
    path = _prepare_out(out, overwrite)
    tmp = path.with_name(path.name + ".partial")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)

    t0 = time.perf_counter()
    n_held = int(round(n_scenes * float(heldout_fraction)))
    held = set(np.random.default_rng([seed, 7]).permutation(n_scenes)[:n_held].tolist())
    splits_of = ["heldout" if i in held else "train" for i in range(n_scenes)]
    scenes = {k: [] for k in ("scene_id", "split", *CAMERAS, *SEG_COLUMNS, "scene")}
    qa = {k: [] for k in ("scene_id", "split", "question", "answer", "qtype")}

    def _add(row: dict, questions: list[tuple]) -> None:
        for k in scenes:
            scenes[k].append(row[k])
        for q, a, t in questions:
            for k, v in zip(("scene_id", "split", "question", "answer", "qtype"), (row["scene_id"], row["split"], q, a, t)):
                qa[k].append(v)

    bar = tqdm(total=n_scenes, desc="vqa scenes", disable=not progress)
    try:
        if workers == 1:
            env = _vqa_env(image_size)
            try:
                for i in range(n_scenes):
                    _add(*_render_vqa_scene(env, i, seed, splits_of[i], per_scene))
                    bar.update(1)
            finally:
                env.close()
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            block = max(1, min(100, n_scenes // (4 * workers)))  # small blocks: progress, and no worker idles long at the end
            jobs = [(list(range(a, min(a + block, n_scenes))), seed, splits_of[a:a + block], per_scene)
                    for a in range(0, n_scenes, block)]
            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_vqa_worker_init,
                                     initargs=(int(image_size),)) as pool:
                for rendered in pool.map(_vqa_worker_render, jobs):  # in submission order: scene order
                    for r in rendered:
                        _add(*r)
                    bar.update(len(rendered))
    finally:
        bar.close()

    pq.write_table(
        pa.table(
            {
                "scene_id": pa.array(scenes["scene_id"], pa.int32()),
                "split": pa.array(scenes["split"], pa.string()),
                "front": pa.array(scenes["front"], pa.binary()),
                "wrist": pa.array(scenes["wrist"], pa.binary()),
                **{c: pa.array(scenes[c], pa.binary()) for c in SEG_COLUMNS},
                "scene": pa.array(scenes["scene"], pa.string()),
            }
        ),
        tmp / SCENES_FILE,
    )
    pq.write_table(
        pa.table({k: pa.array(v, pa.int32() if k == "scene_id" else pa.string()) for k, v in qa.items()}),
        tmp / QA_FILE,
    )
    qtypes = Counter(qa["qtype"])
    answers: dict[str, Counter] = {}
    for q, a in zip(qa["qtype"], qa["answer"]):
        if q != "caption":
            answers.setdefault(q, Counter())[a] += 1
    splits = {
        s: {"scenes": sum(1 for x in scenes["split"] if x == s), "items": sum(1 for x in qa["split"] if x == s)} for s in SPLITS
    }
    wall = time.perf_counter() - t0
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "image_size": int(image_size),
        "cameras": list(CAMERAS),
        "seed": seed,
        "heldout_fraction": float(heldout_fraction),
        "n_scenes": n_scenes,
        "n_items": len(qa["question"]),
        "splits": splits,
        "qtypes": {q: qtypes.get(q, 0) for q in QTYPES},
        "answers": {q: dict(c.most_common()) for q, c in answers.items()},
        "words": world_words(),
        "wall_time_s": round(wall, 2),
        "workers": workers,
    }
    (tmp / META_FILE).write_text(json.dumps(meta, indent=1))
    if path.exists():
        shutil.rmtree(path)  # checked above: empty, or overwrite=True
    tmp.rename(path)
    return VQASummary(
        out=str(path),
        n_scenes=n_scenes,
        n_items=meta["n_items"],
        splits=splits,
        qtypes=meta["qtypes"],
        wall_time_s=wall,
        seconds_per_1000_scenes=wall / n_scenes * 1000,
        image_size=int(image_size),
        seed=seed,
    )


class VQACorpus:
    """Items of one split ("train", "heldout" or "all"); images decoded lazily, once per scene."""

    def __init__(self, path: str | Path, split: str = "train"):
        import pyarrow.parquet as pq

        self.path = Path(path)
        meta_file = self.path / META_FILE
        if not meta_file.exists():
            raise FileNotFoundError(
                f"{self.path} is not a VQA corpus (no {META_FILE}); build one with `python collect.py kind=vqa out={self.path}`"
            )
        self.meta = json.loads(meta_file.read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{meta_file} has format {self.meta.get('format')!r}, expected {FORMAT!r}")
        if split not in SPLITS + ("all",):
            raise ValueError(f"split must be one of {SPLITS + ('all',)}, got {split!r}")
        self.split = split
        qa = pq.read_table(self.path / QA_FILE).to_pydict()
        keep = [i for i, s in enumerate(qa["split"]) if split == "all" or s == split]
        self._qa = {k: [v[i] for i in keep] for k, v in qa.items()}
        names = pq.read_schema(self.path / SCENES_FILE).names
        self.has_segmentation = all(c in names for c in SEG_COLUMNS)
        cols = ["scene_id", "split", *CAMERAS, "scene", *(SEG_COLUMNS if self.has_segmentation else ())]
        sc = pq.read_table(self.path / SCENES_FILE, columns=cols).to_pydict()
        rows = [i for i, s in enumerate(sc["split"]) if split == "all" or s == split]
        self._png = {sc["scene_id"][i]: {c: sc[c][i] for c in CAMERAS} for i in rows}
        self._seg_png = {sc["scene_id"][i]: {c: sc[k][i] for c, k in zip(CAMERAS, SEG_COLUMNS)}
                         for i in rows} if self.has_segmentation else {}
        self._scene_json = {sc["scene_id"][i]: sc["scene"][i] for i in rows}
        self._decoded: dict[int, dict[str, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self._qa["question"])

    def images(self, scene_id: int) -> dict[str, np.ndarray]:
        if scene_id not in self._decoded:
            self._decoded[scene_id] = {c: decode_png(b) for c, b in self._png[scene_id].items()}
        return self._decoded[scene_id]

    def segmentation(self, scene_id: int) -> dict[str, np.ndarray]:
        """Camera -> uint8 [H, W] instance labels (the SEG_* convention of `sim.tabletop.env`)."""
        if not self.has_segmentation:
            raise ValueError(
                f"{self.path} (format version {self.meta.get('version')}) has no segmentation columns {SEG_COLUMNS}; "
                f"regenerate it with `python collect.py kind=vqa out={self.path} overwrite=true` (version {VERSION})")
        return {c: decode_png(b, gray=True) for c, b in self._seg_png[scene_id].items()}

    def scene(self, scene_id: int) -> dict:
        """The scene's SceneSpec.to_dict()."""
        return json.loads(self._scene_json[scene_id])

    def __getitem__(self, i: int) -> VQAItem:
        if not -len(self) <= i < len(self):
            raise IndexError(f"item {i} out of range for {len(self)} items")
        q = self._qa
        sid = int(q["scene_id"][i])
        return VQAItem(self.images(sid), q["question"][i], q["answer"][i], q["qtype"][i], sid, q["split"][i])

    def __iter__(self):
        for i in range(len(self)):
            yield self[i]

    @property
    def scene_ids(self) -> list[int]:
        return sorted(self._png)

    def texts(self) -> list[str]:
        return self._qa["question"] + self._qa["answer"]


def item_field(item: Any, name: str):
    """A field of a corpus item: a VQAItem, any object with that attribute, or a mapping."""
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


def open_corpus(corpus: Any, split: str):
    """A corpus object, or a path opened with `anchoralign.data.vqa.VQACorpus(path, split)`."""
    if isinstance(corpus, (str, Path)):
        path = Path(corpus)
        if not path.exists():
            raise FileNotFoundError(f"VQA corpus {path} does not exist; build it with `python collect.py kind=vqa out={path}`")
        return VQACorpus(path, split)
    return corpus
