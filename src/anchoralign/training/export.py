"""`export/`: what a trained policy needs to act anywhere, without Lightning.

- `model.safetensors`: the policy's weights (backbone incl. LoRA, action queries, proprio
  projector, action head, align head; the anchor teacher is not part of the policy);
- `config.yaml`: the resolved run config (rebuilds the same modules);
- `norm_stats.json`: q01/q99 bounds to normalise proprio and de-normalise actions;
- `meta.json`: chunk size, action dim, cameras, image size, the eval crop.
`anchoralign.models.policy.load_rollout_policy(export_dir)` loads it back.
"""

from __future__ import annotations

import json
from pathlib import Path

from omegaconf import OmegaConf
from safetensors.torch import save_model

from anchoralign.data.normalize import NormStats
from anchoralign.models.policy import VLAPolicy


def export_policy(policy: VLAPolicy, out_dir: str | Path, config: dict, norm_stats: NormStats | None,
                  meta: dict | None = None) -> Path:
    if norm_stats is None:
        raise ValueError("cannot export a policy without normalisation stats (the DataModule computes them in setup())")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    # save_model handles tied weights (e.g. Qwen's tied embeddings / LM head), save_file does not.
    save_model(policy, str(out / "model.safetensors"))
    OmegaConf.save(OmegaConf.create(config), out / "config.yaml")
    norm_stats.save(out / "norm_stats.json")
    m = {"chunk_size": policy.chunk_size, "action_dim": int(policy.action_head.action_dim),
         "num_action_queries": policy.num_action_queries, "finetune": policy.finetune, **(meta or {})}
    (out / "meta.json").write_text(json.dumps(m, indent=2))
    return out
