"""Convert an RLDS builder dir (e.g. OpenVLA's ``libero_spatial_no_noops``) into a LeRobot v3.0 dataset.

    python -m anchoralign.data.rlds.convert src=/data/modified_libero_rlds/libero_spatial_no_noops/1.0.0 \\
        out=/data/lerobot/libero_spatial image_size=128

The output is in the project conventions (gripper 1 = closed, state 8, cameras front/wrist, keys of
docs/design.md §4), so ``data=lerobot data.root=OUT`` trains on it with the default key map. Frames are kept
as stored, i.e. for LIBERO still rotated 180° relative to the simulator (evaluation rotates sim frames).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm.auto import tqdm

from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.writer import LeRobotWriter
from anchoralign.data.rlds.reader import RLDSEpisodeSource
from anchoralign.paths import conf_dir

_CONF_DIR = conf_dir()


@dataclass
class ConvertStats:
    out: Path
    episodes: int
    frames: int
    seconds: float


def _resize(frames: np.ndarray, size: int | None) -> np.ndarray:
    if size is None or frames.shape[1:3] == (size, size):
        return frames
    return np.stack([np.asarray(Image.fromarray(f).resize((size, size), Image.BICUBIC)) for f in frames])


def convert_rlds_to_lerobot(
    source: RLDSEpisodeSource,
    out: str | os.PathLike,
    image_size: int | None = None,
    codec: str = "av1",
    crf: int = 20,
    max_episodes: int | None = None,
    robot_type: str = "panda",
    overwrite: bool = False,
    progress: bool = True,
) -> ConvertStats:
    """Write every episode of ``source`` (or the first ``max_episodes``) to ``out`` as LeRobot v3.0.

    ``image_size`` resizes frames to a square (bicubic); ``None`` keeps the stored size.
    """
    t0 = time.perf_counter()
    n = source.num_episodes if max_episodes is None else min(int(max_episodes), source.num_episodes)
    if n == 0:
        raise ValueError(f"{source.source_path}: no episodes to convert")
    first = source.frame_images(0, 0)
    cams = {L.DEFAULT_CAMERA_KEYS[c]: (image_size, image_size) if image_size else first[c].shape[:2]
            for c in source.camera_names}
    frames = 0
    with LeRobotWriter(out, cameras=cams, fps=int(round(source.fps)), robot_type=robot_type, codec=codec,
                       crf=crf, overwrite=overwrite) as w:
        for ep in tqdm(range(n), desc=f"RLDS -> LeRobot {Path(out).name}", disable=not progress):
            imgs = source.episode_images(ep)
            w.add_episode(
                task=source.instruction(ep),
                states=source.states(ep),
                actions=source.actions(ep),
                images={L.DEFAULT_CAMERA_KEYS[c]: _resize(imgs[c], image_size) for c in source.camera_names},
            )
            frames += source.episode_length(ep)
        root = w.finalize()
    return ConvertStats(Path(root), n, frames, time.perf_counter() - t0)


def _main() -> None:
    import hydra
    from omegaconf import DictConfig, OmegaConf

    @hydra.main(config_path=str(_CONF_DIR), config_name="convert_rlds", version_base="1.3")
    def run(cfg: DictConfig) -> None:
        src_kw = OmegaConf.to_container(cfg.source, resolve=True) if cfg.get("source") else {}
        source = RLDSEpisodeSource(cfg.src, name=cfg.name, version=cfg.version, split=cfg.split, **src_kw)
        stats = convert_rlds_to_lerobot(source, cfg.out, image_size=cfg.image_size, codec=cfg.codec, crf=cfg.crf,
                                        max_episodes=cfg.max_episodes, robot_type=cfg.robot_type,
                                        overwrite=cfg.overwrite)
        print(f"wrote {stats.episodes} episodes / {stats.frames} frames from {source.source_path} to {stats.out} "
              f"in {stats.seconds:.1f} s ({stats.frames / max(stats.seconds, 1e-9):.0f} frames/s)")

    run()


if __name__ == "__main__":
    _main()
