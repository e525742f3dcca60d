"""`export/`: what a trained policy needs to act anywhere, without Lightning or its pretrained weights.

The layout, its typed specs and the one loader live in `anchoralign.models.artefact` (the models
floor, so evaluation, analysis and the server read it without importing training);
`anchoralign.models.artefact.load_policy(export_dir)` loads it back, and
`anchoralign.models.rollout.load_rollout_policy(export_dir)` wraps it for env rollouts.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from anchoralign.data.normalize import NormStats
from anchoralign.models.artefact import save_policy
from anchoralign.models.policy import VLAPolicy


def export_policy(policy: VLAPolicy, out_dir: str | Path, config: Mapping[str, Any], norm_stats: NormStats | None,
                  meta: Mapping[str, Any] | None = None, components: Mapping[str, Any] | None = None) -> Path:
    """Write `out_dir` (see models/artefact.py); `components` are optional registered extras
    (e.g. a FAST action tokenizer) saved beside the weights."""
    return save_policy(policy, out_dir, config, norm_stats, meta, components)
