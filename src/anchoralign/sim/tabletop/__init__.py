"""The embedded tabletop world: a robosuite Panda, coloured objects, plates, two cameras.

API (stable; other modules code against it):
  sample_scene(rng_or_seed, split="train"|"heldout", n_objects=(3, 4), n_plates=1) -> SceneSpec
  env = TabletopEnv(TabletopConfig(...)); obs = env.reset(seed, scene=None)
  obs, success, done, info = env.step(action7)     # project-convention action (DESIGN.md §4)
  ScriptedExpert(env).act(obs) -> action7
"""

import os

# mujoco picks its GL backend when first imported: offscreen CPU rendering unless told otherwise
os.environ.setdefault("MUJOCO_GL", "osmesa")
os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

from .vocabulary import COLOURS, SHAPES, TRAIN_COLOURS, HELDOUT_COLOURS, TRAIN_SHAPES, HELDOUT_SHAPES, world_words  # noqa: E402
from .scene import ObjectSpec, SceneSpec, sample_scene  # noqa: E402
from .env import TabletopConfig, TabletopEnv, Observation  # noqa: E402
from .expert import ScriptedExpert  # noqa: E402

__all__ = [
    "COLOURS", "SHAPES", "TRAIN_COLOURS", "HELDOUT_COLOURS", "TRAIN_SHAPES", "HELDOUT_SHAPES", "world_words",
    "ObjectSpec", "SceneSpec", "sample_scene",
    "TabletopConfig", "TabletopEnv", "Observation",
    "ScriptedExpert",
]
