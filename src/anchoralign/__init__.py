"""AnchorAlign: finetune VLA policies with Vision-Language Anchoring and Language-Action Alignment."""

import os as _os

# MuJoCo and PyOpenGL choose their GL backend when first imported, and any module of this package
# may be the first to import them: default to offscreen CPU rendering (OSMesa) here, before that
# can happen, unless the user chose a backend (MUJOCO_GL=egl on a GPU node).
_os.environ.setdefault("MUJOCO_GL", "osmesa")
_os.environ.setdefault("PYOPENGL_PLATFORM", "egl" if _os.environ["MUJOCO_GL"] == "egl" else "osmesa")

__version__ = "0.1.0"
