"""Meta-World versions of the scene axes (docs/design.md §7.5, §7.6): through `rand_vec` (object and
goal placement) and `hand_init_pos` (Meta-World is mocap-driven, so robot_init moves the hand)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from anchoralign.sim.perturbations.base import Perturbation, unit_sphere

from .tasks import paraphrases


@dataclass(frozen=True)
class MWScene:
    """What a Meta-World episode starts from: the task's rand_vec (obj xyz, goal xyz, ...) and hand."""

    task: str
    rand_vec: tuple[float, ...]
    hand_init_pos: tuple[float, float, float]


class MWRobotInit(Perturbation):
    """The hand starts r = 2L cm away from its default, in a random direction (z kept >= 0.05)."""

    axis: ClassVar[str] = "robot_init"
    hooks = frozenset({"scene"})

    def _scene(self, scene: MWScene, rng):
        d = 0.02 * self.level * unit_sphere(rng, 3)
        h = np.asarray(scene.hand_init_pos) + d
        h[2] = max(h[2], 0.05)
        self.params.update(offset=[round(float(v), 4) for v in d], radius=0.02 * self.level)
        return replace(scene, hand_init_pos=tuple(float(v) for v in h))


class MWLayout(Perturbation):
    """The object's initial xy shifted 3L cm in a random direction (outside the training box at high L)."""

    axis: ClassVar[str] = "layout"
    hooks = frozenset({"scene"})

    def _scene(self, scene: MWScene, rng):
        a = rng.uniform(-math.pi, math.pi)
        dist = 0.03 * self.level
        rv = list(scene.rand_vec)
        rv[0] += dist * math.cos(a)
        rv[1] += dist * math.sin(a)
        self.params.update(distance=dist, angle=round(float(a), 4))
        return replace(scene, rand_vec=tuple(rv))


class MWPositionSwap(Perturbation):
    """Object and goal exchange their xy (LIBERO-PRO swap mapped onto rand_vec); needs a 6-D rand_vec."""

    axis: ClassVar[str] = "position_swap"
    hooks = frozenset({"scene"})

    def _scene(self, scene: MWScene, rng):
        rv = list(scene.rand_vec)
        if len(rv) < 6:
            self.params.update(skipped=f"rand_vec has {len(rv)} entries; no goal to swap with")
            return scene
        rv[0], rv[1], rv[3], rv[4] = rv[3], rv[4], rv[0], rv[1]
        self.params.update(swapped="object<->goal xy")
        return replace(scene, rand_vec=tuple(rv))


POLITE = ("could you please {x}?", "please {x}, thank you", "{x}, carefully and without touching anything else",
          "the robot should now {x}", "when you are ready, {x} and then stop")


class MWLanguage(Perturbation):
    """L1-2: one of the task's three paraphrases; L3-5: a paraphrase wrapped in a polite/verbose form."""

    hooks = frozenset({"instruction"})

    def _instruction(self, text: str, rng, scene) -> str:
        alts = paraphrases(scene.task) if scene is not None else (text,)
        out = str(alts[int(rng.integers(len(alts)))])
        if self.level >= 3:
            out = POLITE[int(rng.integers(len(POLITE)))].format(x=out)
        return out


class MWLanguageRephrase(MWLanguage):
    axis: ClassVar[str] = "language_rephrase"


class MWLanguageRewrite(MWLanguage):
    axis: ClassVar[str] = "language_rewrite"


MW_AXES = {c.axis: c for c in (MWRobotInit, MWLayout, MWPositionSwap, MWLanguageRephrase, MWLanguageRewrite)}
GENERIC_AXES = ("clean", "camera", "lighting", "background", "sensor_noise")
VALID_AXES = GENERIC_AXES + tuple(MW_AXES)
