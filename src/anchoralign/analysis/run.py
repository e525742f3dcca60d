"""`python analyze.py ckpt=PATH analysis=NAME`: dispatch to one analysis and write its results.

Dispatch is by the analysis config's own `_target_` (no registry to edit): each
`conf/analysis/<name>.yaml` names a function and its keyword arguments, and `main` calls it
through `hydra.utils.instantiate` with `out_dir` (the run directory) added. A function that
returns an `AnalysisResult` gets `results.json`, `results.md`, its PNG figures and its
TensorBoard scalars/curves/figures (`tb/`) written here; any other return value is passed
through (the function wrote its own outputs, e.g. `analysis=aggregate`).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from anchoralign import paths
from anchoralign.analysis.report import AnalysisResult, write_result

log = logging.getLogger(__name__)


def main(cfg: DictConfig) -> Any:
    from hydra.utils import instantiate

    node = cfg.get("analysis")
    if node is None or "_target_" not in node:
        raise ValueError("analyze.py needs analysis=NAME, one of the files in conf/analysis/ "
                         "(each names its function with _target_)")
    out_dir = paths.run_dir(cfg, "outputs/analyze", prefer_hydra=True)
    out_dir.mkdir(parents=True, exist_ok=True)
    if cfg.get("torch_threads"):
        import torch

        torch.set_num_threads(int(cfg.torch_threads))
    log.info("analysis %s -> %s", node._target_, out_dir)
    from hydra.errors import InstantiationException

    try:
        result = instantiate(node, out_dir=str(out_dir))
    except InstantiationException as e:
        if e.__cause__ is not None:  # the analysis's own error says what is wrong; drop Hydra's wrapper
            raise e.__cause__ from None
        raise
    if isinstance(result, AnalysisResult):
        write_result(result, out_dir, tensorboard=bool(cfg.get("tensorboard", True)))
        (out_dir / "analysis_config.yaml").write_text(OmegaConf.to_yaml(cfg))
        print(result.markdown)
        print(f"\nwrote {out_dir}/results.json, results.md, {len(result.figures)} figure(s) and tb/")
    return result
