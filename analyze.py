"""Analyses of trained policies: `python analyze.py ckpt=PATH analysis=diagnostic|cka|probes|...`."""

import hydra
from omegaconf import DictConfig


@hydra.main(config_path="conf", config_name="analyze", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from anchoralign.analysis.run import main as run_analysis

    run_analysis(cfg)


if __name__ == "__main__":
    main()
