"""The embedded tabletop world: a robosuite Panda, coloured objects, plates, two cameras.

API (stable; other modules code against it):
  sample_scene(rng_or_seed, split="train"|"heldout", n_objects=(3, 4), n_plates=1) -> SceneSpec
  env = TabletopEnv(TabletopConfig(...)); obs = env.reset(seed, scene=None)
  obs, success, done, info = env.step(action7)     # project-convention action (DESIGN.md §4)
  env.render_segmentation() -> {camera: uint8 [H, W]}  # instance labels (env.SEG_* convention)
  ScriptedExpert(env).act(obs) -> action7
"""

from .vocabulary import COLOURS, SHAPES, TRAIN_COLOURS, HELDOUT_COLOURS, TRAIN_SHAPES, HELDOUT_SHAPES, world_words
from .scene import ObjectSpec, SceneSpec, sample_scene
from .env import TabletopConfig, TabletopEnv, Observation
from .expert import ScriptedExpert

__all__ = [
    "COLOURS", "SHAPES", "TRAIN_COLOURS", "HELDOUT_COLOURS", "TRAIN_SHAPES", "HELDOUT_SHAPES", "world_words",
    "ObjectSpec", "SceneSpec", "sample_scene",
    "TabletopConfig", "TabletopEnv", "Observation",
    "ScriptedExpert",
]
