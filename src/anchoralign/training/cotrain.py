"""What the co-training arms add to a run, built before training so bad input fails first.

- `build_cotrain(cfg, ...)`: the `cotrain` node -> a `CotrainVQA` (the VQA corpus opened and every
  image decoded now; `+experiment=cotrain`, `cotrain_ki`).
- `fit_fast_tokenizer(cfg, datamodule)`: FAST fitted on the train split's normalised chunks
  (`objective.lambda_fast > 0`, `+experiment=cotrain_ki`).
The fitted tokenizer travels in the checkpoint (training/module.py) and in the export, as the
artefact's registered `fast_tokenizer` component (models/artefact.py: `export/fast_tokenizer/`).
"""

from __future__ import annotations

import logging
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from anchoralign.data.fast_tokenizer import FastTokenizer, dataset_chunks
from anchoralign.data.vqa_cotrain import CotrainVQASource
from anchoralign.training.module import CotrainVQA

log = logging.getLogger(__name__)


def default_corpus(cfg: DictConfig) -> Path:
    return Path(str(OmegaConf.select(cfg, "paths.data_dir", default="data"))) / "vqa"


def build_cotrain(cfg: DictConfig, num_cameras: int, image_size: int) -> CotrainVQA | None:
    """The VQA side of co-training, or None when `objective.lambda_vqa` is 0."""
    if float(OmegaConf.select(cfg, "objective.lambda_vqa", default=0.0) or 0.0) <= 0:
        return None
    node = cfg.get("cotrain")
    if node is None:
        raise ValueError("objective.lambda_vqa > 0 but the config has no `cotrain` node; use +experiment=cotrain")
    corpus = node.get("corpus")
    if corpus is None:  # the embedded corpus: rendered when missing, as the VQA-retention callback does
        corpus = default_corpus(cfg)
        n = int(node.get("generate_scenes") or 0)
        if not corpus.exists() and n > 0:
            from anchoralign.data.vqa import collect_vqa

            log.info("VQA corpus %s is missing: rendering %d scenes (co-training reads its train split)", corpus, n)
            collect_vqa(n_scenes=n, out=corpus, progress=False)
    source = CotrainVQASource(corpus, num_cameras=num_cameras, image_size=int(node.get("image_size") or image_size),
                              format=str(node.get("format", "auto")), split=str(node.get("split", "train")),
                              image_root=node.get("image_root"), max_items=node.get("max_items"))
    log.info("co-training on %s: %d VQA items, %d per step", source.describe(), len(source), int(node.batch_size))
    return CotrainVQA(source=source, batch_size=int(node.batch_size), seed=int(node.get("seed", cfg.get("seed", 0))))


def fit_fast_tokenizer(cfg: DictConfig, datamodule) -> FastTokenizer | None:
    """FAST fitted on the train episodes' chunks, or None when `objective.lambda_fast` is 0."""
    if float(OmegaConf.select(cfg, "objective.lambda_fast", default=0.0) or 0.0) <= 0:
        return None
    node = cfg.get("fast") or {}
    chunks = dataset_chunks(datamodule.source, datamodule.norm_stats, datamodule.chunk_size, datamodule.train_episodes)
    tok = FastTokenizer.fit(chunks, scale=float(node.get("scale", 10.0)), vocab_size=int(node.get("vocab_size", 256)))
    n = sum(len(x) for x in tok.encode_batch(chunks)) / len(chunks)
    log.info("FAST tokenizer: %d tokens fitted on %d chunks, %.1f tokens per chunk (%d values)",
             tok.vocab_size, len(chunks), n, chunks.shape[1] * chunks.shape[2])
    return tok
