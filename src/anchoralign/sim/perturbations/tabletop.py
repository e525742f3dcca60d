"""The tabletop world under a perturbation: the env the evaluation runner steps.

Per episode: draw the clean scene exactly as `TabletopEnv.reset(seed)` would, let the axis edit it
(scene hooks), reset, set the instruction the policy reads, apply model edits (then re-render the
first frame, since it was drawn before them), and corrupt every third-person frame (step hooks).
The previous episode's model edits are restored first: the env keeps one compiled model
(hard_reset=False), so edits would otherwise leak into the next episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..rendering import close_renderer, open_renderer
from .base import EpisodeSpec, Perturbation, SimContext, episode_rng

BACKGROUND_GEOMS = (
    "table_visual", "floor", "wall_rear_visual", "wall_left_visual", "wall_right_visual",
    "wall_leftcorner_visual", "wall_rightcorner_visual", "wall_front_visual",
)
WORKSPACE_PIVOT = (0.0, 0.0, 0.7)  # like LIBERO's: workspace centre, 10 cm below the table top
# Progress stages of a pick-and-place episode (`TabletopEvalEnv.progress`): where a failing policy
# stops says which part holds it back (never near the target: perception; near it but no lift: control).
REACH_RADIUS = 0.04  # m: gripper centre within 4 cm of the target's centre
LIFT_HEIGHT = 0.03  # m: the target rose 3 cm above where it stood
# regrasped: the gripper was commanded closed a second time after opening (a policy that retries after
# a close that missed; the expert's re-grasp, data/collect.py "Re-grasp demos")
STAGES = ("reached", "touched", "lifted", "wrong_object", "regrasped")
GRIP_CLOSED = 0.5  # gripper command above this closes (the action convention: 1 = closed)


@dataclass
class TabletopEvalConfig:
    image_size: int = 64
    max_steps: int = 200
    split: str = "train"
    n_objects: tuple[int, int] = (3, 4)
    n_plates: int = 1
    max_objects: int = 14  # room for layout/clutter distractors (4 objects + 10 at clutter L5)
    # frames rendered only when read (TabletopConfig.lazy_frames): the rollout runner reads them only at
    # the steps where the policy is queried or a video records
    lazy_frames: bool = True


class TabletopEvalEnv:
    """Wraps `anchoralign.sim.tabletop.TabletopEnv`; `base_env` is what the scripted expert drives."""

    def __init__(self, cfg: TabletopEvalConfig | None = None):
        from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

        self.cfg = cfg = cfg or TabletopEvalConfig()
        self.base_env = TabletopEnv(
            TabletopConfig(
                image_size=cfg.image_size,
                n_objects=tuple(cfg.n_objects),
                n_plates=cfg.n_plates,
                max_steps=cfg.max_steps,
                split=cfg.split,
                max_objects=max(cfg.max_objects, int(cfg.n_objects[1])),
                lazy_frames=cfg.lazy_frames,
            )
        )
        self.max_steps = cfg.max_steps
        self._small_shadow_map()
        self._cache: dict[tuple, Perturbation] = {}
        self._active: Perturbation | None = None
        self._rng: np.random.Generator | None = None
        self._t = 0
        self.instruction = ""
        self.scene = None
        self.clean_scene = None

    def _small_shadow_map(self) -> None:
        """The lighting axis may switch shadows on; with MuJoCo's 4096² default map a CPU frame is
        ~12x slower. The map size is fixed when the render context is made, so remake it at 512²
        (no effect on clean frames: the world's light casts no shadow)."""
        env = self.base_env
        env.model.vis.quality.shadowsize = 512
        old = env._renderer
        close_renderer(old)
        env._renderer = open_renderer(env.model, old.height, old.width)

    # ---- handles for the model hooks -----------------------------------------------------------
    def context(self) -> SimContext:
        env = self.base_env
        import mujoco

        def upload(tid: int) -> None:
            r = env._renderer  # mujoco.Renderer: its GL context must be current for the upload
            r._gl_context.make_current()
            mujoco.mjr_uploadTexture(env.model, r._mjr_context, tid)

        return SimContext(
            model=env.model,
            data=env.data,
            front_camera=env.camera_names.get("front", "front"),
            wrist_camera=env.camera_names.get("wrist"),
            workspace_center=WORKSPACE_PIVOT,
            table_geoms=BACKGROUND_GEOMS,
            upload_texture=upload,
        )

    def perturbation(self, axis: str, level: int, options: dict | None = None, seed: int = 0) -> Perturbation:
        from . import make_perturbation

        key = (axis, int(level), tuple(sorted((options or {}).items())))
        if key not in self._cache:
            self._cache[key] = make_perturbation(axis, level, seed, **(options or {}))
        return self._cache[key]

    # ---- episode -------------------------------------------------------------------------------
    def reset_episode(self, spec: EpisodeSpec):
        from anchoralign.sim.tabletop import sample_scene

        from . import instruction_source

        env = self.base_env
        if self._active is not None:
            self._active.restore(self.context())
            self._active = None
        p = self.perturbation(spec.axis, spec.level, spec.options, spec.seed)
        p.begin_episode()
        self._rng = rng = episode_rng(spec.seed, f"{spec.axis}:{spec.level}", spec.episode)
        c = env.cfg
        clean = sample_scene(int(spec.seed), split=c.split, n_objects=c.n_objects, n_plates=c.n_plates)
        scene = p.apply_scene(clean, rng)
        if len(scene.objects) > c.max_objects:
            scene = scene.replace(objects=scene.objects[: c.max_objects])  # never drops the target
            p.params["truncated_to"] = c.max_objects
        obs = env.reset(int(spec.seed), scene=scene)
        text = clean.instruction if instruction_source(p) == "clean" else scene.instruction
        text = p.apply_instruction(text, rng, scene)
        env.instruction = self.instruction = obs.instruction = text
        self._active = p
        if p.level > 0 and "model" in p.hooks:
            p.apply_model(self.context(), rng)
            obs.images = env.render()  # the reset frame predates the edit
        self.scene, self.clean_scene = scene, clean
        self._t = 0
        self._stages = dict.fromkeys(STAGES, False)
        self._closes, self._grip_closed = 0, False
        self._min_dist = float("inf")
        self._target_z0 = float(env.object_pos(scene.target)[2])
        self._track_stages()
        return self._post(obs)

    def _track_stages(self) -> None:
        env, s, st = self.base_env, self.scene, self._stages
        p = env.object_pos(s.target)
        d = float(np.linalg.norm(env.eef_pos - p))
        self._min_dist = min(self._min_dist, d)
        st["reached"] |= d < REACH_RADIUS
        st["lifted"] |= bool(p[2] > self._target_z0 + LIFT_HEIGHT)
        if not st["touched"]:
            st["touched"] = env.gripper_touching(s.target)
        if not st["wrong_object"]:
            st["wrong_object"] = any(env.gripper_touching(i) for i in range(len(s.objects)) if i != s.target)

    @property
    def progress(self) -> dict[str, Any]:
        """This episode so far: which stages it reached (booleans, see STAGES) and the gripper's
        closest approach to the target (m)."""
        if self.scene is None:
            return {}
        return {**self._stages, "min_target_dist": round(self._min_dist, 4)}

    def _post(self, obs):
        p = self._active
        if p is not None and p.level > 0 and "step" in p.hooks and "front" in obs.images:
            obs.images["front"] = p.apply_step(obs.images["front"], self._t, self._rng)
        return obs

    def step(self, action) -> tuple[Any, bool, bool]:
        obs, success, done, _ = self.base_env.step(action)
        self._t += 1
        closed = float(np.asarray(action).reshape(-1)[6]) > GRIP_CLOSED
        self._closes += closed and not self._grip_closed
        self._grip_closed = closed
        self._stages["regrasped"] = self._closes >= 2
        self._track_stages()
        return self._post(obs), bool(success), bool(done)

    def make_expert(self):
        """The scripted expert on the underlying env (it reads the true, perturbed scene)."""
        from anchoralign.sim.tabletop import ScriptedExpert

        return ScriptedExpert(self.base_env)

    @property
    def params(self) -> dict[str, Any]:
        return dict(self._active.params) if self._active is not None else {}

    def close(self) -> None:
        if self._active is not None:
            try:
                self._active.restore(self.context())
            except Exception:  # closing anyway
                pass
        self._active = None
        self.base_env.close()


def make_tabletop_env(**kw: Any) -> TabletopEvalEnv:
    """Picklable factory target (`conf/benchmark/tabletop*.yaml: env._target_`)."""
    if "n_objects" in kw:
        kw["n_objects"] = tuple(kw["n_objects"])
    return TabletopEvalEnv(TabletopEvalConfig(**kw))
