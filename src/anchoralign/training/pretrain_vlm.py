"""Pretraining of the tiny VLM on the embedded world's VQA/caption corpus.

`python train.py +experiment=pretrain_vlm` -> `run_pretrain(cfg)`: renders the corpus when absent,
builds the tiny Prismatic-style composite from random weights (conv-stem towers by default) and
trains it in two stages inside one Trainer run (the shared `trainer`, `callbacks` and `logger`
groups, so it checkpoints to `<run>/checkpoints/last.ckpt` and an interrupted run resumes):

1. `pretrain.tower_steps` steps of dense vision supervision only: from the corpus's per-pixel
   instance labels every LM-input patch learns the colour and kind of what it shows and that
   thing's 3-D position and height (`data/vqa_patches.py`); the LM does not run. This is a
   detector's pretraining in miniature; the next-token loss alone taught from-scratch towers shape
   far too slowly (README, "The tiny VLM").
2. the next-token loss on the answers (captions are answers to a describe-question), with the dense
   terms kept at `pretrain.patch_loss_weight`, the LM warming up from zero and the vision side at
   `vision_lr_scale` x lr.

It logs to TensorBoard in `<run>/tb`, scores the held-out split (`data/vqa_scoring.py`; the score goes
into `metrics.json`, and through `pretrain.results`, a writer the config names, into
`<run>/eval/vqa/results.{json,md}` in `eval.py benchmark=vqa`'s format), and writes a self-contained backbone
folder `<run>/export/backbone` (config.json, model.safetensors, tokenizer/) that `load_tiny_vlm(path)`
reads. With `pretrain.install: true` the folder is also copied to `src/anchoralign/assets/tiny_vlm/`
(what `backbone=tiny_vlm` loads).
"""

from __future__ import annotations

import json
import math
import shutil
import time
from datetime import timedelta
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from lightning.pytorch.utilities import rank_zero_only
from torch import nn
from torch.nn import functional as F
from torch.utils.data import DataLoader, Dataset

from anchoralign.data.schema import CAMERAS
from anchoralign.data.vqa import images_to_tensor, open_corpus
from anchoralign.data.vqa_scoring import VQAExample, score_examples
from anchoralign.paths import resolve_path, run_dir
from anchoralign.training.resume import resolve_ckpt_path
from anchoralign.training.train_policy import instantiate_named


def run_dir_from_cfg(cfg) -> Path:
    """The run directory (anchoralign.paths.run_dir), created; a timestamped one outside any app."""
    out = run_dir(cfg, fallback=Path.cwd() / "outputs" / time.strftime("pretrain_vlm_%Y%m%d_%H%M%S"))
    out.mkdir(parents=True, exist_ok=True)
    return out


# Dense vision targets of a scene (data/vqa_patches.py), [scenes, cameras * grid^2 (, 4)] per patch and
# [scenes, cameras, 8 objects (, grid^2)] per object.
DENSE_KEYS = ("patch_colour", "patch_kind", "patch_geometry", "patch_geometry_mask", "object_weights", "object_shape",
              "object_colour")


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
        self.dense: dict[str, torch.Tensor] = {}
        self.referents: list[tuple[torch.Tensor, torch.Tensor]] = []
        if patch_grid:
            from anchoralign.data.vqa_patches import object_patch_weights, patch_geometry, patch_targets, question_referents

            cols: dict[str, list[np.ndarray]] = {k: [] for k in DENSE_KEYS}
            for sid, qas in zip(self.scene_ids, self.qas):
                seg, scene = corpus.segmentation(sid), corpus.scene(sid)
                # per question, where the things it names are (the referent loss); ragged over scenes
                pts, masks = zip(*(question_referents(q, t, scene) for q, _, t in qas))
                self.referents.append((torch.from_numpy(np.stack(pts)), torch.from_numpy(np.stack(masks))))
                # per camera, in DENSE_KEYS order: the per-patch targets, then the per-object ones
                per_cam = [(*patch_targets(seg[c], scene, patch_grid), *patch_geometry(seg[c], scene, patch_grid),
                            *object_patch_weights(seg[c], scene, patch_grid)) for c in CAMERAS]
                for k, key in enumerate(DENSE_KEYS):
                    parts = [t[k] for t in per_cam]  # patches concatenate over cameras; objects stack per camera
                    cols[key].append(np.concatenate(parts) if key.startswith("patch_") else np.stack(parts))
            self.dense = {k: torch.from_numpy(np.stack(v)) for k, v in cols.items()}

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
        batch.update({k: v[ix] for k, v in self.dense.items()})
        if self.referents:  # [questions in the batch, slots, 3] in the packed order (scene by scene)
            batch["referent_xyz"] = torch.cat([self.referents[i][0] for i in idx])
            batch["referent_mask"] = torch.cat([self.referents[i][1] for i in idx])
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


# Parameter-name prefixes of the vision side (towers + projector, and pretraining's dense read-outs),
# which trains at lr * vision_lr_scale once the LM trains.
VISION_SIDE = ("vision_backbone.", "projector.", "patch_heads.")


class VLMPretrainModule(L.LightningModule):
    """The tiny VLM's two pretraining stages (module docstring) as one LightningModule."""

    def __init__(self, backbone, lr: float = 1e-3, weight_decay: float = 0.01, warmup_steps: int = 100,
                 max_steps: int = 3000, min_lr_ratio: float = 0.05, loss_weighting: str = "token",
                 vision_lr_scale: float = 1.0, patch_loss_weight: float = 0.0, tower_steps: int = 0,
                 geometry_loss_weight: float = 1.0, referent_loss_weight: float = 0.0,
                 referent_positions: str = "all"):
        super().__init__()
        if not vision_lr_scale > 0:
            raise ValueError(f"pretrain.vision_lr_scale must be > 0, got {vision_lr_scale}")
        if not patch_loss_weight >= 0:
            raise ValueError(f"pretrain.patch_loss_weight must be >= 0, got {patch_loss_weight}")
        if not 0 <= tower_steps < max_steps:
            raise ValueError(f"pretrain.tower_steps={tower_steps} must be in [0, max_steps={max_steps})")
        if tower_steps and not patch_loss_weight > 0:
            raise ValueError("pretrain.tower_steps > 0 trains the towers on the dense targets alone: set pretrain.patch_loss_weight > 0")
        if not referent_loss_weight >= 0:
            raise ValueError(f"pretrain.referent_loss_weight must be >= 0, got {referent_loss_weight}")
        if referent_loss_weight > 0 and not patch_loss_weight > 0:
            raise ValueError("pretrain.referent_loss_weight > 0 reads the corpus's labels with the dense targets: "
                             "set pretrain.patch_loss_weight > 0 (or referent_loss_weight=0)")
        self.patch_loss_weight, self.geometry_loss_weight = patch_loss_weight, geometry_loss_weight
        if referent_positions not in ("all", "first"):
            raise ValueError(f"pretrain.referent_positions must be 'all' or 'first', got {referent_positions!r}")
        self.referent_loss_weight, self.referent_positions = referent_loss_weight, referent_positions
        if referent_loss_weight > 0:
            # where the things a question names are, read from the LM's state at the answer (not exported):
            # the answer words only say "left" for a comparison, these say where both things are, so the
            # LM's attention learns to fetch a named object's position (its tokens carry it: the dense
            # geometry term) instead of a guess. Trains at the LM's lr (not a VISION_SIDE prefix).
            from anchoralign.data.vqa_patches import REFERENT_DIMS, REFERENT_SLOTS

            self.referent_head = nn.Linear(backbone.hidden_size, REFERENT_SLOTS * len(REFERENT_DIMS))
        self.tower_steps = int(tower_steps)
        if patch_loss_weight > 0:
            # read-outs of the projected patches (the LM's vision inputs); not exported
            from anchoralign.data.vqa_patches import GEOMETRY_DIMS, PATCH_COLOURS, PATCH_KINDS

            d = backbone.hidden_size
            from anchoralign.sim.tabletop.vocabulary import COLOURS, SHAPES

            self.patch_heads = nn.ModuleDict({"colour": nn.Linear(d, len(PATCH_COLOURS)),
                                              "kind": nn.Linear(d, len(PATCH_KINDS)),
                                              "geometry": nn.Linear(d, len(GEOMETRY_DIMS)),
                                              # each object's pooled patches name its shape and colour (the
                                              # towers' object probe, as a loss)
                                              "object_shape": nn.Linear(d, len(SHAPES)),
                                              "object_colour": nn.Linear(d, len(COLOURS))})
        self.vision_lr_scale = vision_lr_scale
        self.loss_weighting = loss_weighting
        self.backbone = backbone
        self.lr, self.weight_decay = lr, weight_decay
        self.warmup_steps, self.max_steps, self.min_lr_ratio = warmup_steps, max_steps, min_lr_ratio
        self.val_examples: list[VQAExample] = []
        # one entry per validation pass (metrics.json "curve"; kept in checkpoints so a resumed run has all of it)
        self.curve: list[dict[str, Any]] = []
        self._val_dense: dict[str, list[float]] = {}
        # this process's training steps per stage, validation passes excluded (metrics.json "train_step_s")
        self.step_seconds: dict[str, list[float]] = {"towers": [], "vqa": []}
        self._step_start: tuple[str, float] | None = None

    def in_tower_stage(self) -> bool:
        return self.global_step < self.tower_steps

    def _losses(self, batch, weighting: str, answer: bool = True):
        """(answer loss or None, {dense or referent term: (loss, accuracy or None)}); the towers run once for all."""
        patches = self.backbone.embed_images(batch["images"])
        loss, terms = None, {}
        if answer and self.referent_loss_weight > 0:
            if "referent_xyz" not in batch:
                raise ValueError("pretrain.referent_loss_weight > 0 needs the dense targets (pretrain.patch_loss_weight > 0)")
            loss, states, question = self.backbone.packed_answer_loss(
                batch["images"], batch["questions"], batch["answers"], weighting=weighting, patches=patches,
                return_states=True)
            # every state that predicts an answer token ("all": "front left" needs the mug's y at "front"
            # too), or each question's first one ("first")
            mask = batch["referent_mask"][question]
            if self.referent_positions == "first":
                mask = mask & torch.cat([question.new_ones(1, dtype=torch.bool), question[1:] != question[:-1]])[:, None]
            if bool(mask.any()):
                pred = self.referent_head(states).reshape(len(question), *batch["referent_xyz"].shape[1:])[mask]
                terms["referent"] = (self.referent_loss_weight
                                     * F.smooth_l1_loss(pred, batch["referent_xyz"][question][mask], beta=0.1), None)
        elif answer:
            loss = self.backbone.packed_answer_loss(batch["images"], batch["questions"], batch["answers"],
                                                    weighting=weighting, patches=patches)
        if self.patch_loss_weight > 0:
            if "patch_kind" not in batch:
                raise ValueError("pretrain.patch_loss_weight > 0 needs a corpus with segmentation (format version >= 3)")
            for name in ("colour", "kind"):
                logits, tgt = self.patch_heads[name](patches).flatten(0, 1), batch[f"patch_{name}"].flatten()
                fg = batch["patch_kind"].flatten() > 0  # accuracy on patches that show something (most show table)
                acc = (logits.argmax(-1) == tgt)[fg].float().mean() if bool(fg.any()) else None
                terms[name] = (F.cross_entropy(logits, tgt), acc)
            b, n = batch["object_weights"].shape[:2]
            pooled = batch["object_weights"] @ patches.reshape(b, n, -1, patches.shape[-1])  # [B, cams, 8, d]
            for name in ("object_shape", "object_colour"):
                tgt = batch[name].flatten()
                logits = self.patch_heads[name](pooled).flatten(0, 2)
                seen = tgt >= 0
                if bool(seen.any()):
                    terms[name] = (F.cross_entropy(logits[seen], tgt[seen]),
                                   (logits[seen].argmax(-1) == tgt[seen]).float().mean())
            mask = batch["patch_geometry_mask"]
            if bool(mask.any()):
                pred = self.patch_heads["geometry"](patches)[mask]
                terms["geometry"] = (self.geometry_loss_weight * F.smooth_l1_loss(pred, batch["patch_geometry"][mask], beta=0.1),
                                     None)
        return loss, terms

    def _log_step(self, prefix: str, batch, answer, terms) -> torch.Tensor:
        n = sum(len(q) for q in batch["questions"])
        zero = torch.zeros((), device=self.device)
        dense = sum((loss for name, (loss, _) in terms.items() if name != "referent"), zero)
        # the referent term carries its own weight (referent_loss_weight); the dense ones share patch_loss_weight
        total = self.patch_loss_weight * dense + terms.get("referent", (zero, None))[0] + (answer if answer is not None else 0.0)
        sync = prefix == "val"  # validation means over every rank's batches (no-op in one process)
        self.log(f"{prefix}/loss", total, prog_bar=True, batch_size=n, sync_dist=sync)
        if answer is not None:
            self.log(f"{prefix}/answer_loss", answer, batch_size=n, sync_dist=sync)
        for name, (loss, acc) in terms.items():
            self.log(f"{prefix}/referent_loss" if name == "referent" else f"{prefix}/patch_{name}_loss", loss, batch_size=n,
                     sync_dist=sync)
            if acc is not None:
                self.log(f"{prefix}/patch_{name}_acc", acc, batch_size=n, prog_bar=prefix == "val", sync_dist=sync)
        if prefix == "train":
            self.log("train/stage", 1.0 if self.in_tower_stage() else 2.0, batch_size=n)
        return total

    def on_train_batch_start(self, batch, batch_idx):
        self._step_start = ("towers" if self.in_tower_stage() else "vqa", time.perf_counter())

    def on_train_batch_end(self, outputs, batch, batch_idx):
        if self._step_start is not None:  # forward, backward, the gradient all-reduce under DDP, the optimizer step
            stage, t0 = self._step_start
            self.step_seconds[stage].append(time.perf_counter() - t0)

    def training_step(self, batch, _idx):
        tower_stage = self.in_tower_stage()
        return self._log_step("train", batch, *self._losses(batch, self.loss_weighting, answer=not tower_stage))

    def validation_step(self, batch, _idx):
        answer, terms = self._losses(batch, "token", answer=not self.in_tower_stage())
        for name, (_, acc) in terms.items():
            if acc is not None:
                self._val_dense.setdefault(name, []).append(float(acc))
        self._log_step("val", batch, answer, terms)

    def on_validation_epoch_end(self):
        dense, self._val_dense = self._val_dense, {}
        if self.trainer.sanity_checking:
            return
        # lm_steps: the steps the LM has trained so far (0 through the tower stage)
        point: dict[str, Any] = {"step": int(self.global_step), "lm_steps": max(0, int(self.global_step) - self.tower_steps),
                                 # this rank's validation batches (under DDP each rank validates its own share)
                                 "dense_accuracy": {k: float(np.mean(v)) for k, v in sorted(dense.items())}}
        if self.val_examples and not self.in_tower_stage():
            # every rank scores the same examples with the same weights, so the numbers agree across ranks
            s = score_examples(self.backbone, self.val_examples, split="val", progress=False)
            self.log("val/accuracy", s.accuracy, prog_bar=True, rank_zero_only=True)
            for t, (a, _) in s.per_type.items():
                self.log(f"val/acc_{t}", a, rank_zero_only=True)
            point.update(accuracy=s.accuracy, questions=s.n, per_type={t: a for t, (a, _) in s.per_type.items()})
        self.curve.append(point)

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        checkpoint["pretrain_curve"] = list(self.curve)

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        self.curve = list(checkpoint.get("pretrain_curve", []))

    def lr_factor(self, step: int, vision: bool) -> float:
        """Multiplier of `lr` at `step`. Vision side: warmup, full lr through the tower stage, then
        vision_lr_scale x a cosine to min_lr_ratio. LM: zero through the tower stage (it does not run),
        then warmup and the same cosine over the remaining steps."""
        s0 = self.tower_steps
        if not vision and step < s0:
            return 0.0
        warm = min(1.0, (step - (0 if vision else s0) + 1) / max(1, self.warmup_steps))
        if step < s0:
            return warm
        t = min(1.0, (step - s0) / max(1, self.max_steps - s0))
        cos = self.min_lr_ratio + (1 - self.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * t))
        return warm * cos * (self.vision_lr_scale if vision else 1.0)

    def configure_optimizers(self):
        # groups: (vision side?, decayed?). Once the LM trains, towers + projector run at lr * vision_lr_scale:
        # at full lr a randomly initialised projector washed the image signal out before the LM had
        # learnt to attend to it (experiments/vision_needle.py, trainable_towers).
        groups: dict[tuple[bool, bool], list] = {}
        for n, p in self.named_parameters():
            n = n.removeprefix("backbone.")
            if p.requires_grad:
                decayed = not (p.dim() < 2 or "norm" in n or "embed" in n)
                groups.setdefault((n.startswith(VISION_SIDE), decayed), []).append(p)
        keys = sorted(groups)
        opt = torch.optim.AdamW([{"params": groups[k], "weight_decay": self.weight_decay if k[1] else 0.0, "lr": self.lr}
                                 for k in keys], lr=self.lr)
        lambdas = [(lambda step, vis=vis: self.lr_factor(step, vis)) for vis, _ in keys]
        return {"optimizer": opt, "lr_scheduler": {"scheduler": torch.optim.lr_scheduler.LambdaLR(opt, lambdas),
                                                   "interval": "step"}}


def _step_summary(seconds: dict[str, list[float]], skip: int = 5) -> dict[str, float | int | None]:
    """Median seconds per training step of this process in each stage, the first `skip` of a stage left out
    when it has more than twice as many (start-up), and how many steps were timed (a resumed run times only
    the steps it trained): the figure `benchmarks.pretrain_speed` compares across process counts."""
    out: dict[str, float | int | None] = {"steps_timed": sum(len(v) for v in seconds.values())}
    for name, part in seconds.items():
        part = part[skip:] if len(part) > 2 * skip else part
        out[name] = float(np.median(part)) if part else None
    return out


def _world_size(trainer_cfg) -> int:
    """Processes the trainer config asks for (devices x nodes; 1 for "auto" or a device list)."""
    devices = trainer_cfg.get("devices", 1)
    n = int(devices) if isinstance(devices, int) or (isinstance(devices, str) and devices.isdigit()) else 1
    return max(1, n) * max(1, int(trainer_cfg.get("num_nodes", 1) or 1))


@rank_zero_only
def rank_zero_print(*args) -> None:
    print(*args, flush=True)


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

    rank_zero_print(f"[pretrain_vlm] generating the VQA corpus ({pc.n_scenes} scenes) into {path}")
    collect_vqa(n_scenes=int(pc.n_scenes), out=path, seed=int(pc.get("corpus_seed", 0)),
                image_size=int(pc.get("image_size", 64)), heldout_fraction=float(pc.get("heldout_fraction", 0.1)),
                overwrite=False, workers=int(pc.get("corpus_workers", 1)))
    return path


def load_split(path: Path, split: str, limit: int | None = None, patch_grid: int | None = None) -> SceneQADataset:
    return SceneQADataset(open_corpus(path, split), limit_items=limit, patch_grid=patch_grid)


def run_pretrain(cfg) -> dict:
    """Pretrain the tiny VLM; returns {"backbone_dir", "accuracy", "per_type", "wall_time_s", ...}."""
    from lightning.pytorch.loggers import TensorBoardLogger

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
        stem = pc.get("conv_stem")
        backbone = build_tiny_vlm(seed=seed, num_cameras=int(pc.get("num_cameras", 2)), image_size=int(pc.get("image_size", 64)),
                                  patch_size=int(pc.get("patch_size", 8)), projector_merge=int(pc.get("projector_merge", 1)),
                                  conv_stem=[int(w) for w in stem] if stem else None,
                                  coord_channels=bool(pc.get("coord_channels", False)))
    patch_w = float(pc.get("patch_loss_weight", 0.0))
    # the dense targets live on the LM's vision-token grid (after any patch merge)
    grid = math.isqrt(backbone.num_vision_tokens // backbone.num_cameras) if patch_w > 0 else None
    train = load_split(corpus, pc.train_split, pc.get("max_train_items"), grid)
    val = load_split(corpus, pc.eval_split, pc.get("max_eval_items"), grid)
    rank_zero_print(f"[pretrain_vlm] corpus {corpus}: {train.num_questions} train questions ({len(train)} scenes), "
                    f"{val.num_questions} {pc.eval_split} questions ({len(val)} scenes)")
    max_steps = int(cfg.trainer.max_steps)
    module = VLMPretrainModule(backbone, lr=float(pc.lr), weight_decay=float(pc.weight_decay),
                               warmup_steps=int(pc.warmup_steps), max_steps=max_steps,
                               loss_weighting=str(pc.get("loss_weighting", "token")),
                               vision_lr_scale=float(pc.get("vision_lr_scale", 1.0)), patch_loss_weight=patch_w,
                               tower_steps=int(pc.get("tower_steps", 0)),
                               geometry_loss_weight=float(pc.get("geometry_loss_weight", 1.0)),
                               referent_loss_weight=float(pc.get("referent_loss_weight", 0.0)),
                               referent_positions=str(pc.get("referent_positions", "all")))
    module.val_examples = val.examples(int(pc.get("val_generate_items", 256)))
    g = torch.Generator().manual_seed(seed)
    train_dl = DataLoader(train, batch_size=int(pc.scenes_per_batch), shuffle=True, drop_last=True, generator=g,
                          collate_fn=train.collate, num_workers=0)
    val_dl = DataLoader(val, batch_size=int(pc.scenes_per_batch), shuffle=False, collate_fn=val.collate, num_workers=0)
    # the shared trainer, callbacks and logger groups (conf/experiment/pretrain_vlm.yaml sets their sizes).
    # With trainer=ddp_cpu (or trainer=ddp on GPUs) each of the trainer's processes runs this function up to
    # fit() and takes scenes_per_batch scenes a step from its share of the corpus (Lightning's distributed
    # sampler): a step then sees world_size x scenes_per_batch scenes.
    world = _world_size(cfg.trainer)
    callbacks = instantiate_named(cfg.get("callbacks"))
    loggers = instantiate_named(cfg.get("logger"))
    trainer: L.Trainer = instantiate(cfg.trainer, callbacks=callbacks, logger=loggers or False,
                                     val_check_interval=min(int(cfg.trainer.val_check_interval), max(1, len(train_dl) // world)),
                                     max_time=timedelta(minutes=float(pc.max_time_min)) if pc.get("max_time_min") else None)
    trainer.fit(module, train_dl, val_dl, ckpt_path=resolve_ckpt_path(cfg, run))
    ckpt_cbs = [c for c in callbacks if isinstance(c, L.pytorch.callbacks.ModelCheckpoint) and c.dirpath]
    if ckpt_cbs:  # the final state, whatever step the periodic saves stopped at (every rank calls it; rank 0 writes)
        trainer.save_checkpoint(str(Path(ckpt_cbs[0].dirpath) / "last.ckpt"))
    train_s = time.perf_counter() - t0
    if not trainer.is_global_zero:  # rank 0 exports, scores and installs; the others are done
        return {"task": "pretrain_vlm", "global_rank": trainer.global_rank}

    backbone.eval()
    out_dir = run / "export" / "backbone"
    backbone.save_pretrained(out_dir)
    score = score_examples(backbone, val.examples(pc.get("max_eval_questions")), split=pc.eval_split,
                           batch_size=int(pc.get("eval_batch_size", 128)), progress=bool(pc.get("progress", True)))
    if pc.get("results"):  # the config's writer of <run>/eval/vqa (conf/experiment/pretrain_vlm.yaml: eval.py's format)
        instantiate(pc.results)(score, run / "eval" / "vqa", checkpoint=str(out_dir),
                                wall_s=time.perf_counter() - t0 - train_s)
    print(score.table())
    metrics = {"task": "pretrain_vlm", "backbone_dir": str(out_dir), "init_from": pc.get("init_from"), "accuracy": score.accuracy,
               "per_type": {t: a for t, (a, _) in score.per_type.items()}, "eval_questions": score.n,
               "per_group": {g: a for g, (a, _) in score.per_group.items()},
               "accuracy_without_caption": score.accuracy_without("caption"),
               "train_questions": train.num_questions, "train_scenes": len(train), "steps": int(trainer.global_step),
               "tower_steps": module.tower_steps, "wall_time_s": time.perf_counter() - t0,
               "train_time_s": train_s, "threads": torch.get_num_threads(), "processes": trainer.world_size,
               "batches_per_epoch": int(trainer.num_training_batches),  # per process: its share of the corpus
               "train_step_s": _step_summary(module.step_seconds),
               "scenes_per_step": int(pc.scenes_per_batch) * trainer.world_size, "curve": module.curve}
    (run / "metrics.json").write_text(json.dumps(metrics, indent=2))
    if pc.get("install", False):
        dest = tiny_vlm_asset_dir()
        if dest.exists():
            shutil.rmtree(dest)
        shutil.copytree(out_dir, dest)
        (dest / "pretrain_metrics.json").write_text(json.dumps(metrics, indent=2))
        metrics["installed_to"] = str(dest)
    return metrics
