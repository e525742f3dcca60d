"""Rendered scenes with the simulator's answer to "where is it?": the target locator's training data.

A scene costs a reset of the tabletop world and one render of its cameras (~28 ms here), no expert
and no demo. Each is a `Sample` the way the DataModule yields one (float images, instruction,
normalised proprio; no actions: every action step is padding, so L_action ignores it) plus its
GROUNDING_FEATURES in world metres: the target's x, y and height and the target plate's x, y, as the
scripted expert reads them (models/grounding.py says why the locator learns from these).

The arm starts from the world's home pose with its joints offset by a noise drawn per scene from
`robot_noise` (rad): wider than the episodes' own 0.02 so the wrist camera also sees the table from
the poses an episode passes through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from anchoralign.data.normalize import NormStats
from anchoralign.data.schema import Sample
from anchoralign.data.transforms import to_float_chw

# far above the expert's episode seeds (seed * 1_000_003 + attempt) and the benchmarks' (< 10^7)
SCENE_SEED_BASE = 2**30


def scene_grounding(scene) -> np.ndarray:
    """[5] GROUNDING_FEATURES of a SceneSpec, world metres."""
    o, p = scene.objects[scene.target], scene.plates[scene.target_plate]
    return np.array([o.xy[0], o.xy[1], o.height, p.xy[0], p.xy[1]], np.float32)


@dataclass
class RenderedScenes(Dataset):
    frames: list[dict[str, np.ndarray]]  # camera -> uint8 [H, W, 3]
    instructions: list[str]
    proprio: np.ndarray  # [N, 8] raw
    grounding: np.ndarray  # [N, 5] world metres
    cameras: tuple[str, ...]
    norm_stats: NormStats
    chunk_size: int

    def __len__(self) -> int:
        return len(self.instructions)

    def __getitem__(self, i: int) -> Sample:
        k = int(self.chunk_size)
        return Sample(images=to_float_chw(self.frames[i], self.cameras),
                      instruction=self.instructions[i],
                      proprio=torch.from_numpy(self.norm_stats.normalize_proprio(self.proprio[i].astype(np.float32))),
                      actions=torch.zeros(k, 7), action_is_pad=torch.ones(k, dtype=torch.bool),
                      episode_index=-1, frame_index=0)


def render_scenes(n: int, norm_stats: NormStats, chunk_size: int, cameras: tuple[str, ...] = ("front", "wrist"),
                  image_size: int = 128, seed: int = 0, robot_noise: tuple[float, float] = (0.02, 0.15),
                  progress: bool = True) -> RenderedScenes:
    """`n` train-split tabletop scenes (held-out colours and shapes never appear as targets)."""
    from tqdm.auto import tqdm

    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv
    from anchoralign.sim.tabletop.scene import sample_scene

    lo, hi = (float(robot_noise), float(robot_noise)) if np.isscalar(robot_noise) else map(float, robot_noise)
    if int(n) < 1 or not 0 <= lo <= hi:
        raise ValueError(f"render_scenes: n must be >= 1 and robot_noise a range 0 <= lo <= hi; got n={n}, "
                         f"robot_noise={robot_noise}")
    rng = np.random.default_rng(seed)
    env = TabletopEnv(TabletopConfig(image_size=int(image_size), split="train", cameras=tuple(cameras)))
    frames, texts, props, ground = [], [], [], []
    try:
        for i in tqdm(range(int(n)), desc="render locator scenes", unit="scene", disable=not progress, leave=False):
            s = SCENE_SEED_BASE + int(seed) * 100_003 + i
            scene = sample_scene(s, split="train", n_objects=env.cfg.n_objects, n_plates=env.cfg.n_plates,
                                 robot_noise=float(rng.uniform(lo, hi)))
            obs = env.reset(s, scene=scene)
            frames.append({c: obs.images[c] for c in cameras})
            texts.append(obs.instruction)
            props.append(np.asarray(obs.proprio, np.float32))
            ground.append(scene_grounding(scene))
    finally:
        env.close()
    return RenderedScenes(frames, texts, np.stack(props), np.stack(ground), tuple(cameras), norm_stats, int(chunk_size))
