"""Rendered scenes with the simulator's answer to "where is it?": the target locator's training data.

A scene costs a reset of the tabletop world and one render of its cameras (~28 ms here), no expert
and no demo. Each is a `Sample` the way the DataModule yields one (float images, instruction,
normalised proprio; no actions: every action step is padding, so L_action ignores it) plus its
GROUNDING_FEATURES in world metres: the target's x, y and height and the target plate's x, y, as the
scripted expert reads them (models/grounding.py says why the locator learns from these).

The arm starts from the world's home pose with its joints offset by a noise drawn per scene from
`robot_noise` (rad): wider than the episodes' own 0.02 so the wrist camera also sees the table from
the poses an episode passes through.

`render_hover_scenes` places the gripper instead, by inverse kinematics, pointing down above the target
at an offset, height and heading drawn per scene: what the wrist camera sees while an episode hovers
near its target, for the locator's wrist refinement (models/grounding.py). Their `grounding` is the
same five numbers; the refinement's label (the target relative to the gripper) comes from it and the
scene's raw proprio (`models.grounding.gripper_offset`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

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
    from anchoralign.sim.tabletop.scene import sample_scene

    lo, hi = (float(robot_noise), float(robot_noise)) if np.isscalar(robot_noise) else map(float, robot_noise)
    if int(n) < 1 or not 0 <= lo <= hi:
        raise ValueError(f"render_scenes: n must be >= 1 and robot_noise a range 0 <= lo <= hi; got n={n}, "
                         f"robot_noise={robot_noise}")
    rng = np.random.default_rng(seed)

    def draw(env, i):
        s = SCENE_SEED_BASE + int(seed) * 100_003 + i
        return s, sample_scene(s, split="train", n_objects=env.cfg.n_objects, n_plates=env.cfg.n_plates,
                               robot_noise=float(rng.uniform(lo, hi)))

    return _render(n, draw, norm_stats, chunk_size, cameras, image_size, "render locator scenes", progress)


def render_hover_scenes(n: int, norm_stats: NormStats, chunk_size: int, cameras: tuple[str, ...] = ("front", "wrist"),
                        image_size: int = 128, seed: int = 0, radius: float = 0.08,
                        heights: tuple[float, float] = (0.07, 0.14), yaw_range: float = 1.0,
                        progress: bool = True) -> RenderedScenes:
    """`n` train-split scenes with the gripper pointing down above the target: offset uniformly within a
    disc of `radius` (m, x/y), at a height drawn from `heights` (m above the table top), its heading
    the home pose's turned by up to `yaw_range` (rad) either way (the expert turns the hand to grasp)."""
    from anchoralign.sim.tabletop.scene import TABLE_TOP_Z, sample_scene

    lo, hi = map(float, heights)
    if int(n) < 1 or not radius > 0 or not 0 <= lo < hi or not yaw_range >= 0:
        raise ValueError(f"render_hover_scenes: n >= 1, radius > 0, heights a range 0 <= lo < hi and yaw_range >= 0; "
                         f"got n={n}, radius={radius}, heights={heights}, yaw_range={yaw_range}")
    rng = np.random.default_rng(seed)
    home_yaw: list[float] = []

    def draw(env, i):
        s = SCENE_SEED_BASE // 2 + int(seed) * 100_003 + i  # apart from render_scenes' seeds
        scene = sample_scene(s, split="train", n_objects=env.cfg.n_objects, n_plates=env.cfg.n_plates, robot_noise=0.0)
        if not home_yaw:  # the home pose's heading, read once from a reset
            env.reset(s, scene=scene)
            home_yaw.append(float(np.arctan2(env.eef_rot[1, 0], env.eef_rot[0, 0])))
        r, a = radius * np.sqrt(rng.uniform()), rng.uniform(-np.pi, np.pi)
        xy = np.asarray(scene.objects[scene.target].xy) + r * np.array([np.cos(a), np.sin(a)])
        pos = (xy[0], xy[1], TABLE_TOP_Z + rng.uniform(lo, hi))
        offsets = env.joint_offsets_for_gripper(pos, home_yaw[0] + rng.uniform(-yaw_range, yaw_range))
        return s, replace(scene, robot_noise=tuple(float(v) for v in offsets))

    return _render(n, draw, norm_stats, chunk_size, cameras, image_size, "render hover scenes", progress)


def _render(n, draw, norm_stats, chunk_size, cameras, image_size, desc, progress) -> RenderedScenes:
    """Reset a tabletop env to `draw(env, i)` -> (seed, SceneSpec) for i < n and keep what its cameras see."""
    from tqdm.auto import tqdm

    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    env = TabletopEnv(TabletopConfig(image_size=int(image_size), split="train", cameras=tuple(cameras)))
    frames, texts, props, ground = [], [], [], []
    try:
        for i in tqdm(range(int(n)), desc=desc, unit="scene", disable=not progress, leave=False):
            s, scene = draw(env, i)
            obs = env.reset(s, scene=scene)
            frames.append({c: obs.images[c] for c in cameras})
            texts.append(obs.instruction)
            props.append(np.asarray(obs.proprio, np.float32))
            ground.append(scene_grounding(scene))
    finally:
        env.close()
    return RenderedScenes(frames, texts, np.stack(props), np.stack(ground), tuple(cameras), norm_stats, int(chunk_size))
