"""Meta-World v3 MT tasks in the project's conventions, with the perturbation hooks.

Protocol (docs/design.md §7.5): per task, episode k uses training goal k of 50 (k mod 50), horizon
≤ 500, success if `info["success"]` is 1 at any step. Frames of the `corner`/`corner2` cameras come out
upside-down and are rotated 180° (`img[::-1, ::-1]`, §7.5).

Conventions: the Sawyer faces +y, so the project's +x (forward) is Meta-World +y and +y (left) is
Meta-World −x; z is up. Translation units: 1 = Meta-World's full action (1 cm of mocap motion per
step). Rotation is ignored (the mocap orientation is fixed). Gripper g ∈ [0, 1] → effort 2g − 1.
Proprio (8): hand position in the project frame, zeros for orientation, gripper opening twice.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from anchoralign.sim.perturbations.base import EpisodeSpec, Perturbation, SimContext, episode_rng
from anchoralign.sim.rendering import close_renderer, open_renderer

from .perturbations import MW_AXES, VALID_AXES, MWScene
from .tasks import MT10, instruction

FLIPPED_CAMERAS = ("corner", "corner2")
N_GOALS = 50
MW_BACKGROUND = ("mat:table_wood", "mat:basic_floor", "mat:wall_metal")
MW_PIVOT = (0.0, 0.6, 0.0)  # workspace centre on the table top


def require_metaworld():
    try:
        import metaworld  # noqa: F401
    except Exception as e:
        raise ImportError(
            f"the metaworld benchmark needs Meta-World 3.x ({type(e).__name__}: {e}); install it: "
            "pip install metaworld==3.1.1"
        ) from e


def to_metaworld(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    if a.shape != (7,) or not np.all(np.isfinite(a)):
        raise ValueError(f"action must be 7 finite numbers, got {a!r}")
    return np.array([-a[1], a[0], a[2], 2.0 * np.clip(a[6], 0.0, 1.0) - 1.0], dtype=np.float32).clip(-1, 1)


def from_metaworld(a: np.ndarray) -> np.ndarray:
    a = np.clip(np.asarray(a, dtype=np.float64).reshape(-1), -1.0, 1.0)
    out = np.zeros(7, np.float32)
    out[0], out[1], out[2] = a[1], -a[0], a[2]
    out[6] = (a[3] + 1.0) / 2.0
    return out


@dataclass
class Observation:
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    instruction: str


@dataclass
class MetaWorldEvalConfig:
    image_size: int = 64
    max_steps: int = 200
    camera: str = "corner2"
    wrist_camera: str | None = "gripperPOV"
    seed: int = 0


class MetaWorldExpert:
    """The task's scripted policy (`metaworld.policies`), in the project's action convention."""

    chunk_size = 1

    def __init__(self, env: "MetaWorldEvalEnv"):
        from metaworld.policies import ENV_POLICY_MAP

        self.env = env
        self._map = ENV_POLICY_MAP
        self._pi = None
        self._task = None

    def reset(self) -> None:
        pass

    def act_chunk(self, obs=None) -> np.ndarray:
        if self._task != self.env.task:
            self._task, self._pi = self.env.task, self._map[self.env.task]()
        return from_metaworld(self._pi.get_action(self.env.raw_obs))[None]


class MetaWorldEvalEnv:
    """One Meta-World env per task, built lazily and kept; suites are task names."""

    def __init__(self, cfg: MetaWorldEvalConfig | None = None, tasks: tuple[str, ...] = MT10):
        require_metaworld()
        self.cfg = cfg or MetaWorldEvalConfig()
        self.max_steps = int(self.cfg.max_steps)
        if self.max_steps > 500:
            raise ValueError("Meta-World episodes are at most 500 steps (max_path_length)")
        self.tasks = tuple(tasks)
        self._envs: dict[str, Any] = {}
        self._bench: dict[str, Any] = {}
        self._renderers: dict[str, Any] = {}
        self._cache: dict[tuple, Perturbation] = {}
        self._active: Perturbation | None = None
        self._rng = None
        self._t = 0
        self.task = ""
        self.instruction = ""
        self.raw_obs = None
        self.u = None

    # ---- building ------------------------------------------------------------------------------
    def _env(self, task: str):
        if task not in self._envs:
            import metaworld

            if task not in metaworld.env_dict.ALL_V3_ENVIRONMENTS:
                raise ValueError(f"unknown Meta-World task {task!r}; e.g. {', '.join(MT10[:4])}")
            mt1 = metaworld.MT1(task, seed=self.cfg.seed)
            env = mt1.train_classes[task]()
            env.model.vis.quality.offsamples = 0
            # A 4096² shadow map costs ~85% of a CPU (OSMesa) frame; 512² looks the same at 64 px.
            env.model.vis.quality.shadowsize = 512
            self._envs[task], self._bench[task] = env, mt1
            self._renderers[task] = open_renderer(env.model, self.cfg.image_size, self.cfg.image_size)
        return self._envs[task]

    def context(self) -> SimContext:
        import mujoco

        u, r = self.u, self._renderers[self.task]

        def upload(tid: int) -> None:
            r._gl_context.make_current()
            mujoco.mjr_uploadTexture(u.model, r._mjr_context, tid)

        return SimContext(model=u.model, data=u.data, front_camera=self.cfg.camera, wrist_camera=self.cfg.wrist_camera,
                          workspace_center=MW_PIVOT, table_geoms=MW_BACKGROUND, upload_texture=upload)

    def perturbation(self, axis: str, level: int, options: dict | None = None, seed: int = 0) -> Perturbation:
        from anchoralign.sim.perturbations import PerturbationError, make_perturbation

        if axis not in VALID_AXES:
            raise PerturbationError(f"axis {axis!r} does not apply to Meta-World; use one of {', '.join(VALID_AXES)}")
        key = (self.task, axis, int(level), tuple(sorted((options or {}).items())))
        if key not in self._cache:
            cls = MW_AXES.get(axis)
            self._cache[key] = cls(level, seed, **(options or {})) if cls else make_perturbation(axis, level, seed, **(options or {}))
        return self._cache[key]

    # ---- episodes ------------------------------------------------------------------------------
    def render(self) -> dict[str, np.ndarray]:
        r, d = self._renderers[self.task], self.u.data
        out = {}
        for key, cam in (("front", self.cfg.camera), ("wrist", self.cfg.wrist_camera)):
            if cam is None:
                continue
            r.update_scene(d, camera=cam)
            img = r.render()
            out[key] = np.ascontiguousarray(img[::-1, ::-1]) if cam in FLIPPED_CAMERAS else img.copy()
        return out

    def _proprio(self) -> np.ndarray:
        o = self.raw_obs
        return np.array([o[1], -o[0], o[2], 0, 0, 0, o[3], o[3]], dtype=np.float32)

    def _observe(self) -> Observation:
        return Observation(self.render(), self._proprio(), self.instruction)

    def reset_episode(self, spec: EpisodeSpec) -> Observation:
        from metaworld import Task

        if self._active is not None and self.u is not None:
            self._active.restore(self.context())
            self._active = None
        task = spec.suite
        u = self._env(task)
        self.u, self.task = u, task
        mt1 = self._bench[task]
        goal = mt1.train_tasks[spec.episode % N_GOALS]
        data = pickle.loads(goal.data)
        clean = MWScene(task, tuple(float(v) for v in data["rand_vec"]), (0.0, 0.6, 0.2))
        p = self.perturbation(spec.axis, spec.level, spec.options, spec.seed)
        p.begin_episode()
        self._rng = rng = episode_rng(spec.seed, f"{task}:{spec.axis}:{spec.level}", spec.episode)
        scene = p.apply_scene(clean, rng)
        data["rand_vec"] = np.asarray(scene.rand_vec)
        u.set_task(Task(env_name=task, data=pickle.dumps(data)))
        u.hand_init_pos = np.asarray(scene.hand_init_pos, dtype=np.float64)
        self.raw_obs, _ = u.reset(seed=int(spec.seed))
        self.instruction = p.apply_instruction(instruction(task), rng, scene)
        self._active = p
        self._t = 0
        if p.level > 0 and "model" in p.hooks:
            p.apply_model(self.context(), rng)
        return self._post(self._observe())

    def _post(self, obs: Observation) -> Observation:
        p = self._active
        if p is not None and p.level > 0 and "step" in p.hooks:
            obs.images["front"] = p.apply_step(obs.images["front"], self._t, self._rng)
        return obs

    def step(self, action) -> tuple[Observation, bool, bool]:
        self.raw_obs, _, _, truncated, info = self.u.step(to_metaworld(action))
        self._t += 1
        success = bool(info.get("success", 0.0) >= 1.0)
        done = success or bool(truncated) or self._t >= self.max_steps
        return self._post(self._observe()), success, done

    def make_expert(self) -> MetaWorldExpert:
        return MetaWorldExpert(self)

    @property
    def params(self) -> dict[str, Any]:
        return dict(self._active.params) if self._active is not None else {}

    def close(self) -> None:
        if self._active is not None and self.u is not None:
            try:
                self._active.restore(self.context())
            except Exception:
                pass
        for r in self._renderers.values():
            close_renderer(r)
        for e in self._envs.values():
            e.close()
        self._envs.clear(), self._renderers.clear()


def make_metaworld_env(tasks=MT10, **kw: Any) -> MetaWorldEvalEnv:
    return MetaWorldEvalEnv(MetaWorldEvalConfig(**kw), tasks=tuple(tasks))
