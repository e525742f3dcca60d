"""Collect the embedded world's data: `python collect.py [kind=demos|vqa] [n_episodes=100] [out=PATH]`."""

import hydra
from omegaconf import DictConfig, OmegaConf


@hydra.main(config_path="conf", config_name="collect", version_base="1.3")
def main(cfg: DictConfig) -> None:
    from anchoralign.data.collect import run_collect

    run_collect(OmegaConf.to_container(cfg, resolve=True))


if __name__ == "__main__":
    main()
