"""Finetune a VLA policy (or pretrain the tiny VLM): `python train.py [+experiment=NAME] [key=value ...]`."""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402


@hydra.main(config_path="conf", config_name="train", version_base="1.3")
def main(cfg: DictConfig):
    from anchoralign.training.run import main as run

    return run(cfg)


if __name__ == "__main__":
    main()
