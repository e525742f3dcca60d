"""Pretraining of the tiny VLM on the embedded world's VQA/caption corpus.

`python train.py +experiment=pretrain_vlm` -> `run_pretrain(cfg)`: builds the tiny Prismatic-style
composite from random weights, trains the whole network with the next-token loss on the answers
(captions are answers to a describe-question; with `pretrain.patch_loss_weight > 0` also a dense
per-patch colour/kind loss on the projected patches, from the corpus's instance labels), logs to
TensorBoard in `<run>/tb`, scores the held-out split, and writes a self-contained backbone folder
`<run>/export/backbone` (config.json, model.safetensors, tokenizer/) that `load_tiny_vlm(path)` reads.
With `pretrain.install: true` the folder is also copied to `src/anchoralign/assets/tiny_vlm/`
(what `backbone=tiny_vlm` loads).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from torch import nn
from torch.nn import functional as F
from torch.utils.data import DataLoader, Dataset

from anchoralign.data.schema import CAMERAS
from anchoralign.evaluation.vqa import VQAExample, images_to_tensor, open_corpus, score_examples


def resolve_path(p: str | Path) -> Path:
    """Relative paths are relative to where the command was started (Hydra may change cwd)."""
    p = Path(str(p))
    if p.is_absolute():
        return p
    try:
        from hydra.utils import get_original_cwd

        return Path(get_original_cwd()) / p
    except (ImportError, ValueError):
        return Path.cwd() / p


def run_dir_from_cfg(cfg) -> Path:
    out = cfg.get("out_dir") if hasattr(cfg, "get") else None  # explicit (scripts, tests)
    if not out:
        try:
            out = cfg.paths.output_dir
        except Exception:  # noqa: BLE001 - no paths group, or ${hydra:...} outside a Hydra app
            out = None
    if not out:
        try:
            from hydra.core.hydra_config import HydraConfig

            out = HydraConfig.get().runtime.output_dir
        except (ImportError, ValueError):
            out = Path.cwd() / "outputs" / time.strftime("pretrain_vlm_%Y%m%d_%H%M%S")
    out = Path(str(out))
    out.mkdir(parents=True, exist_ok=True)
    return out


class SceneQADataset(Dataset):
    """The corpus in memory, one entry per scene: uint8 images (small at 64x64) and its questions.

    Batches are scenes; `PrismaticBackbone.packed_answer_loss` runs all questions of a scene in one
    sequence (the same loss as one sequence per question, several times cheaper).
    """

    def __init__(self, corpus, limit_items: int | None = None, patch_grid: int | None = None):
        by_scene: dict[int, list[tuple[str, str, str]]] = {}
        images: dict[int, torch.Tensor] = {}
        for i, item in enumerate(corpus):
            if limit_items is not None and i >= limit_items:
                break
            sid = int(getattr(item, "scene_id", i))
            if sid not in images:
                images[sid] = images_to_tensor(item.images, as_float=False)
            by_scene.setdefault(sid, []).append((item.question, item.answer, item.qtype))
        if not by_scene:
            raise ValueError("empty VQA split")
        self.scene_ids = sorted(by_scene)
        self.images = torch.stack([images[s] for s in self.scene_ids])
        self.qas = [by_scene[s] for s in self.scene_ids]
        # dense vision targets [scenes, cameras * grid^2] (data/vqa_patches.py), when asked for
        self.patch_colour = self.patch_kind = None
        if patch_grid:
            from anchoralign.data.vqa_patches import patch_targets

            cols, kinds = [], []
            for sid in self.scene_ids:
                seg, scene = corpus.segmentation(sid), corpus.scene(sid)
                per_cam = [patch_targets(seg[c], scene, patch_grid) for c in CAMERAS]
                cols.append(np.concatenate([c for c, _ in per_cam]))
                kinds.append(np.concatenate([k for _, k in per_cam]))
            self.patch_colour, self.patch_kind = torch.from_numpy(np.stack(cols)), torch.from_numpy(np.stack(kinds))

    def __len__(self) -> int:
        return len(self.scene_ids)

    @property
    def num_questions(self) -> int:
        return sum(len(q) for q in self.qas)

    def __getitem__(self, i: int):
        return i

    def collate(self, idx: list[int]) -> dict[str, Any]:
        ix = torch.tensor(idx)
        batch = {"images": self.images[ix].float().div(255.0),
                 "questions": [[q for q, _, _ in self.qas[i]] for i in idx],
                 "answers": [[a for _, a, _ in self.qas[i]] for i in idx]}
        if self.patch_colour is not None:
            batch["patch_colour"], batch["patch_kind"] = self.patch_colour[ix], self.patch_kind[ix]
        return batch

    def examples(self, limit: int | None = None) -> list[VQAExample]:
        out = []
        for i, qas in enumerate(self.qas):
            img = self.images[i]  # uint8; scoring converts per batch
            for q, a, t in qas:
                if limit is not None and len(out) >= limit:
                    return out
                out.append(VQAExample(img, q, a, t, group=int(self.scene_ids[i])))
        return out


# Parameter-name prefixes of the vision side (towers + projector), which trains at lr * vision_lr_scale.
VISION_SIDE = ("vision_backbone.", "projector.")


class VLMPretrainModule(L.LightningModule):
    def __init__(self, backbone, lr: float = 1e-3, weight_decay: float = 0.01, warmup_steps: int = 100,
                 max_steps: int = 3000, min_lr_ratio: float = 0.05, loss_weighting: str = "token",
                 vision_lr_scale: float = 1.0, patch_loss_weight: float = 0.0):
        super().__init__()
        if not vision_lr_scale > 0:
            raise ValueError(f"pretrain.vision_lr_scale must be > 0, got {vision_lr_scale}")
        if not patch_loss_weight >= 0:
            raise ValueError(f"pretrain.patch_loss_weight must be >= 0, got {patch_loss_weight}")
        self.patch_loss_weight = patch_loss_weight
        if patch_loss_weight > 0:
            # linear read-outs of the projected patches (the LM's vision inputs); not exported
            from anchoralign.data.vqa_patches import PATCH_COLOURS, PATCH_KINDS

            d = backbone.hidden_size
            self.patch_heads = nn.ModuleDict({"colour": nn.Linear(d, len(PATCH_COLOURS)),
                                              "kind": nn.Linear(d, len(PATCH_KINDS))})
        self.vision_lr_scale = vision_lr_scale
        self.loss_weighting = loss_weighting
        self.backbone = backbone
        self.lr, self.weight_decay = lr, weight_decay
        self.warmup_steps, self.max_steps, self.min_lr_ratio = warmup_steps, max_steps, min_lr_ratio
        self.val_examples: list[VQAExample] = []

    def _losses(self, batch, weighting: str) -> tuple[torch.Tensor, dict[str, tuple[torch.Tensor, torch.Tensor]]]:
        """(answer loss, {patch term: (loss, accuracy)}); the towers run once for both."""
        patches = self.backbone.embed_images(batch["images"])
        answer = self.backbone.packed_answer_loss(batch["images"], batch["questions"], batch["answers"],
                                                  weighting=weighting, patches=patches)
        terms = {}
        if self.patch_loss_weight > 0:
            if "patch_kind" not in batch:
                raise ValueError("pretrain.patch_loss_weight > 0 needs a corpus with segmentation (format version >= 2)")
            for name, head in self.patch_heads.items():
                logits, tgt = head(patches).flatten(0, 1), batch[f"patch_{name}"].flatten()
                terms[name] = (F.cross_entropy(logits, tgt), (logits.argmax(-1) == tgt).float().mean())
        return answer, terms

    def _log_step(self, prefix: str, batch, answer, terms) -> torch.Tensor:
        n = sum(len(q) for q in batch["questions"])
        total = answer + self.patch_loss_weight * sum((loss for loss, _ in terms.values()), answer.new_zeros(()))
        self.log(f"{prefix}/loss", total, prog_bar=True, batch_size=n)
        if terms:
            self.log(f"{prefix}/answer_loss", answer, batch_size=n)
            for name, (loss, acc) in terms.items():
                self.log(f"{prefix}/patch_{name}_loss", loss, batch_size=n)
                self.log(f"{prefix}/patch_{name}_acc", acc, batch_size=n, prog_bar=prefix == "val")
        return total

    def training_step(self, batch, _idx):
        return self._log_step("train", batch, *self._losses(batch, self.loss_weighting))

    def validation_step(self, batch, _idx):
        self._log_step("val", batch, *self._losses(batch, "token"))

    def on_validation_epoch_end(self):
        if self.val_examples and not self.trainer.sanity_checking:
            s = score_examples(self.backbone, self.val_examples, split="val", progress=False)
            self.log("val/accuracy", s.accuracy, prog_bar=True)
            for t, (a, _) in s.per_type.items():
                self.log(f"val/acc_{t}", a)

    def configure_optimizers(self):
        # groups: (vision side?, decayed?); towers + projector train at lr * vision_lr_scale. At full lr
        # the randomly initialised projector washes the image signal out before the LM has learnt to
        # attend to it; the LM then stays near chance (benchmarks/vision_needle.py, trainable_towers).
        groups: dict[tuple[bool, bool], list] = {}
        for n, p in self.named_parameters():
            n = n.removeprefix("backbone.")
            if p.requires_grad:
                decayed = not (p.dim() < 2 or "norm" in n or "embed" in n)
                groups.setdefault((n.startswith(VISION_SIDE), decayed), []).append(p)
        opt = torch.optim.AdamW([{"params": ps, "weight_decay": self.weight_decay if dec else 0.0,
                                  "lr": self.lr * (self.vision_lr_scale if vis else 1.0)}
                                 for (vis, dec), ps in sorted(groups.items())], lr=self.lr)

        def schedule(step: int) -> float:  # linear warmup, cosine to min_lr_ratio
            if step < self.warmup_steps:
                return (step + 1) / self.warmup_steps
            t = min(1.0, (step - self.warmup_steps) / max(1, self.max_steps - self.warmup_steps))
            return self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))

        return {"optimizer": opt, "lr_scheduler": {"scheduler": torch.optim.lr_scheduler.LambdaLR(opt, schedule),
                                                   "interval": "step"}}


def ensure_corpus(pc) -> Path:
    """The corpus folder; generated with the world's `collect_vqa` when absent and `generate` is set."""
    path = resolve_path(pc.corpus_dir)
    if path.exists() and any(path.iterdir()):
        meta = path / "meta.json"
        have = json.loads(meta.read_text()).get("n_scenes") if meta.is_file() else None
        if have is not None and pc.get("n_scenes") and int(have) < int(pc.n_scenes):
            # e.g. the small corpus the training run's VQA-retention callback renders when none exists
            raise ValueError(
                f"VQA corpus {path} holds {have} scenes but pretraining asks for {pc.n_scenes}: delete it to have "
                f"{pc.n_scenes} scenes generated, or pass pretrain.corpus_dir=OTHER (or pretrain.n_scenes={have} to use it)")
        return path
    if not pc.get("generate", True):
        raise FileNotFoundError(f"VQA corpus {path} not found; run `python collect.py kind=vqa out={path}`")
    from anchoralign.data.vqa import collect_vqa

    print(f"[pretrain_vlm] generating the VQA corpus ({pc.n_scenes} scenes) into {path}")
    collect_vqa(n_scenes=int(pc.n_scenes), out=path, seed=int(pc.get("corpus_seed", 0)),
                image_size=int(pc.get("image_size", 64)), heldout_fraction=float(pc.get("heldout_fraction", 0.1)),
                overwrite=False)
    return path


def _load_split(path: Path, split: str, limit: int | None = None, patch_grid: int | None = None) -> SceneQADataset:
    return SceneQADataset(open_corpus(path, split), limit_items=limit, patch_grid=patch_grid)


def run_pretrain(cfg) -> dict:
    """Pretrain the tiny VLM; returns {"backbone_dir", "accuracy", "per_type", "wall_time_s", ...}."""
    from lightning.pytorch.loggers import TensorBoardLogger

    from anchoralign.evaluation.vqa import vqa_results
    from anchoralign.models.backbones.tiny import build_tiny_vlm, tiny_vlm_asset_dir

    pc = cfg.pretrain
    t0 = time.perf_counter()
    if pc.get("num_threads"):
        torch.set_num_threads(int(pc.num_threads))
    seed = int(cfg.get("seed", 0))
    L.seed_everything(seed, workers=True)
    run = run_dir_from_cfg(cfg)
    corpus = ensure_corpus(pc)

    if pc.get("init_from"):  # continued pretraining from a backbone folder (e.g. a previous run's export)
        from anchoralign.models.backbones.prismatic import PrismaticBackbone

        backbone = PrismaticBackbone.from_pretrained(resolve_path(pc.init_from)).train()
    else:
        backbone = build_tiny_vlm(seed=seed, num_cameras=int(pc.get("num_cameras", 2)),
                                  patch_size=int(pc.get("patch_size", 8)), projector_merge=int(pc.get("projector_merge", 1)))
    patch_w = float(pc.get("patch_loss_weight", 0.0))
    # the dense targets live on the LM's vision-token grid (after any patch merge)
    grid = math.isqrt(backbone.num_vision_tokens // backbone.num_cameras) if patch_w > 0 else None
    train = _load_split(corpus, pc.train_split, pc.get("max_train_items"), grid)
    val = _load_split(corpus, pc.eval_split, pc.get("max_eval_items"), grid)
    print(f"[pretrain_vlm] corpus {corpus}: {train.num_questions} train questions ({len(train)} scenes), "
          f"{val.num_questions} {pc.eval_split} questions ({len(val)} scenes)")
    module = VLMPretrainModule(backbone, lr=float(pc.lr), weight_decay=float(pc.weight_decay),
                               warmup_steps=int(pc.warmup_steps), max_steps=int(pc.max_steps),
                               loss_weighting=str(pc.get("loss_weighting", "token")),
                               vision_lr_scale=float(pc.get("vision_lr_scale", 1.0)), patch_loss_weight=patch_w)
    module.val_examples = val.examples(int(pc.get("val_generate_items", 256)))
    g = torch.Generator().manual_seed(seed)
    train_dl = DataLoader(train, batch_size=int(pc.scenes_per_batch), shuffle=True, drop_last=True, generator=g,
                          collate_fn=train.collate, num_workers=0)
    val_dl = DataLoader(val, batch_size=int(pc.scenes_per_batch), shuffle=False, collate_fn=val.collate, num_workers=0)
    trainer = L.Trainer(
        max_steps=int(pc.max_steps), accelerator=str(pc.get("accelerator", "cpu")), devices=1, logger=TensorBoardLogger(str(run), name="tb", version=""),
        enable_checkpointing=False, val_check_interval=min(int(pc.val_every), len(train_dl)),
        check_val_every_n_epoch=None, limit_val_batches=int(pc.get("val_batches", 4)), log_every_n_steps=10,
        gradient_clip_val=float(pc.get("grad_clip", 1.0)), enable_progress_bar=bool(pc.get("progress", True)),
        deterministic=False, num_sanity_val_steps=0,
        max_time={"minutes": float(pc.max_time_min)} if pc.get("max_time_min") else None,
    )
    trainer.fit(module, train_dl, val_dl)
    train_s = time.perf_counter() - t0

    backbone.eval()
    out_dir = run / "export" / "backbone"
    backbone.save_pretrained(out_dir)
    score = score_examples(backbone, val.examples(pc.get("max_eval_questions")), split=pc.eval_split,
                           batch_size=int(pc.get("eval_batch_size", 128)), progress=bool(pc.get("progress", True)))
    res = vqa_results(score, checkpoint=str(out_dir), wall_s=time.perf_counter() - t0 - train_s)
    res.save(run / "eval" / "vqa")
    print(score.table())
    metrics = {"task": "pretrain_vlm", "backbone_dir": str(out_dir), "init_from": pc.get("init_from"), "accuracy": score.accuracy,
               "per_type": {t: a for t, (a, _) in score.per_type.items()}, "eval_questions": score.n,
               "per_group": {g: a for g, (a, _) in score.per_group.items()},
               "accuracy_without_caption": res.summary["accuracy_without_caption"],
               "train_questions": train.num_questions, "train_scenes": len(train), "steps": int(trainer.global_step), "wall_time_s": time.perf_counter() - t0,
               "train_time_s": train_s, "threads": torch.get_num_threads()}
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if pc.get("install", False):
        dest = tiny_vlm_asset_dir()
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(out_dir, dest)
        (dest / "pretrain_metrics.json").write_text(json.dumps(metrics, indent=2))
        metrics["installed_to"] = str(dest)
    return metrics
