"""Generic perturbation wrappers (docs/design.md §7.6): `make_perturbation(axis, level, seed)`.

Axes: language_rephrase, object_swap, position_swap (LIBERO-PRO); camera, robot_init,
language_rewrite, lighting, background, sensor_noise, layout (LIBERO-Plus); heldout_target and
clutter (the paper's real-robot tests). `clean` is the identity (level 0 of any axis).
"""

from __future__ import annotations

from typing import Any

from .base import MAX_LEVEL, EpisodeSpec, Perturbation, PerturbationError, SimContext, episode_rng
from .language import LanguageRephrase, LanguageRewrite
from .model_axes import Background, Camera, Lighting
from .noise import NOISE_TYPES, SensorNoise, corrupt
from .scene_axes import Clutter, HeldoutTarget, Layout, ObjectSwap, PositionSwap, RobotInit, SceneAxis


class Clean(Perturbation):
    axis = "clean"

    def __init__(self, level: int = 0, seed: int = 0, **kw: Any):
        if level != 0:
            raise PerturbationError(f"axis 'clean' has only level 0, got {level!r}")
        super().__init__(0, seed, **kw)


AXES: dict[str, type[Perturbation]] = {
    cls.axis: cls
    for cls in (
        Clean,
        LanguageRephrase,
        ObjectSwap,
        PositionSwap,
        Camera,
        RobotInit,
        LanguageRewrite,
        Lighting,
        Background,
        SensorNoise,
        Layout,
        HeldoutTarget,
        Clutter,
    )
}


def make_perturbation(axis: str, level: int, seed: int = 0, **options: Any) -> Perturbation:
    """The contract's `Perturbation(axis, level, seed)`; unknown axis or level -> PerturbationError."""
    if axis not in AXES:
        raise PerturbationError(f"unknown perturbation axis {axis!r}; choose one of: {', '.join(AXES)}")
    return AXES[axis](level, seed, **options)


def instruction_source(p: Perturbation) -> str:
    """"clean" when the instruction must keep naming the original scene (object_swap)."""
    return getattr(p, "instruction_from", "perturbed")


__all__ = [
    "AXES", "EpisodeSpec", "MAX_LEVEL", "NOISE_TYPES", "Perturbation", "PerturbationError", "SimContext", "SceneAxis",
    "make_perturbation", "instruction_source", "episode_rng", "corrupt",
]
