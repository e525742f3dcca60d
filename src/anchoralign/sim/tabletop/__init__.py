"""The embedded tabletop world: a robosuite Panda, coloured objects, plates, two cameras.

API (stable; other modules code against it):
  sample_scene(rng_or_seed, split="train"|"heldout", n_objects=(3, 4), n_plates=1) -> SceneSpec
  env = TabletopEnv(TabletopConfig(...)); obs = env.reset(seed, scene=None)
  obs, success, done, info = env.step(action7)     # project-convention action (docs/design.md §4)
  env.render_segmentation() -> {camera: uint8 [H, W]}  # instance labels (env.SEG_* convention)
  ScriptedExpert(env).act(obs) -> action7
"""

from .vocabulary import COLOURS, SHAPES, TRAIN_COLOURS, HELDOUT_COLOURS, TRAIN_SHAPES, HELDOUT_SHAPES
from .scene import ObjectSpec, SceneSpec, sample_scene
from .words import world_words

# The simulator (robosuite, MuJoCo) loads on first use of these names, not on import of the package:
# the objectives, the tokenizer and the data layer read the vocabulary without starting a simulator.
_LAZY = {"TabletopConfig": "env", "TabletopEnv": "env", "Observation": "env", "ScriptedExpert": "expert"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "COLOURS", "SHAPES", "TRAIN_COLOURS", "HELDOUT_COLOURS", "TRAIN_SHAPES", "HELDOUT_SHAPES", "world_words",
    "ObjectSpec", "SceneSpec", "sample_scene",
    "TabletopConfig", "TabletopEnv", "Observation",
    "ScriptedExpert",
]
