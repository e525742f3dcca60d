"""LIBERO, LIBERO-PRO and LIBERO-Plus suites as an evaluation env (protocol in `protocol.py`).

The simulator comes from the `libero` package (LIBERO, or the LIBERO-PRO / LIBERO-plus forks that
replace it); a `backend` object isolates every call into it, so the protocol logic is tested here
with a fake backend. Without the package the env fails at once, naming what to install.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from anchoralign.sim.perturbations.base import EpisodeSpec

from . import protocol as P

INSTALL = {
    "libero": "LIBERO: git clone https://github.com/Lifelong-Robot-Learning/LIBERO && pip install -e LIBERO "
              "(robosuite 1.4, bddl, its assets and init files)",
    "libero_pro": "LIBERO-PRO: git clone https://github.com/Zxy-MLlab/LIBERO-PRO && pip install -e LIBERO-PRO, "
                  "then run its perturbation.py (suites <suite>_{object,swap,lan,task,env}) and fetch its assets",
    "libero_plus": "LIBERO-plus: git clone https://github.com/sylvestf/LIBERO-plus && pip install -e LIBERO-plus, "
                   "and unpack its HF assets (Sylvest/LIBERO-plus assets.zip) into libero/libero/assets",
}


class LiberoBackend(Protocol):
    def n_tasks(self, suite: str) -> int: ...
    def language(self, suite: str, task: int | str) -> str: ...
    def init_states(self, suite: str, task: int | str) -> Any: ...
    def make_env(self, suite: str, task: int | str, size: int) -> Any: ...  # reset/set_init_state/step/seed/close
    def classification(self) -> list[dict]: ...


class RealLiberoBackend:
    """Calls into the installed `libero` package (names as in LIBERO's benchmark module)."""

    def __init__(self, family: str = "libero"):
        try:
            from libero.libero import benchmark, get_libero_path  # noqa: F401
            from libero.libero.envs import OffScreenRenderEnv  # noqa: F401
        except Exception as e:
            raise ImportError(
                f"benchmark {family!r} needs the `libero` package and its assets ({type(e).__name__}: {e}). "
                f"Install {INSTALL.get(family, INSTALL['libero'])}"
            ) from e
        self._benchmark = benchmark
        self._get_path = get_libero_path
        self._suites: dict[str, Any] = {}

    def _suite(self, name: str):
        if name not in self._suites:
            d = self._benchmark.get_benchmark_dict()
            if name not in d:
                raise ValueError(f"the installed libero has no suite {name!r}; it has {sorted(d)[:12]}...")
            self._suites[name] = d[name]()
        return self._suites[name]

    def _task_id(self, suite: str, task: int | str) -> int:
        if isinstance(task, int):
            return task
        names = self._suite(suite).get_task_names()
        return names.index(task)

    def n_tasks(self, suite):
        return self._suite(suite).n_tasks

    def language(self, suite, task):
        return self._suite(suite).get_task(self._task_id(suite, task)).language

    def init_states(self, suite, task):
        return self._suite(suite).get_task_init_states(self._task_id(suite, task))

    def make_env(self, suite, task, size):
        from libero.libero.envs import OffScreenRenderEnv

        t = self._suite(suite).get_task(self._task_id(suite, task))
        bddl = os.path.join(self._get_path("bddl_files"), t.problem_folder, t.bddl_file)
        return OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=size, camera_widths=size)

    def classification(self):
        path = Path(self._get_path("benchmark_root")) / "task_classification.json"
        if not path.exists():
            raise FileNotFoundError(f"{path} not found: LIBERO-Plus suites need the LIBERO-plus package")
        return json.loads(path.read_text())


@dataclass
class Observation:
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    instruction: str


class LiberoEvalEnv:
    """family: "libero" (clean suites), "libero_pro" (axis -> regenerated suite), "libero_plus"
    (axis, level -> the tagged variants, one episode each)."""

    def __init__(self, family: str = "libero", image_size: int = 224, env_seed: int = 7,
                 backend: LiberoBackend | None = None):
        if family not in INSTALL:
            raise ValueError(f"family must be one of {sorted(INSTALL)}, got {family!r}")
        self.family, self.image_size, self.env_seed = family, int(image_size), int(env_seed)
        self.backend = backend if backend is not None else RealLiberoBackend(family)
        self._envs: dict[tuple, Any] = {}
        self._plus: list[dict] | None = None
        self.env = None
        self.max_steps = 0
        self.instruction = ""
        self.params: dict[str, Any] = {}
        self._t = 0

    def _resolve(self, spec: EpisodeSpec) -> tuple[str, int | str, int]:
        """(suite to load, task id or name, init-state index) for one episode."""
        if self.family == "libero_plus" and spec.axis != "clean":
            names = P.plus_variants(self._classification(), spec.suite, spec.axis, spec.level)
            if not names:
                raise ValueError(f"LIBERO-Plus has no {spec.axis} variants of {spec.suite} at level {spec.level}")
            if spec.episode >= len(names):
                raise IndexError(f"cell {spec.suite}/{spec.axis}/L{spec.level} has only {len(names)} variants")
            return spec.suite, names[spec.episode], 0  # one episode per variant, initial_states[0]
        suite = P.pro_suite(spec.suite, spec.axis) if self.family == "libero_pro" else spec.suite
        if self.family == "libero" and spec.axis != "clean":
            raise ValueError("the plain libero benchmark has only the clean axis; use libero_pro or libero_plus")
        task, init = P.episode_slot(spec.episode, self.backend.n_tasks(suite))
        return suite, task, init

    def _classification(self) -> list[dict]:
        if self._plus is None:
            self._plus = list(self.backend.classification())
        return self._plus

    def reset_episode(self, spec: EpisodeSpec) -> Observation:
        suite, task, init = self._resolve(spec)
        key = (suite, task)
        if key not in self._envs:
            env = self.backend.make_env(suite, task, P.RENDER_SIZE)
            env.seed(self.env_seed)  # "seed affects object positions even with a fixed initial state"
            self._envs[key] = env
        self.env = env = self._envs[key]
        self.max_steps = P.max_steps(suite)
        self.instruction = self.backend.language(suite, task)
        states = self.backend.init_states(suite, task)
        env.reset()
        obs = env.set_init_state(states[init])
        for _ in range(P.NUM_WAIT_STEPS):  # let objects settle; not counted in the horizon
            obs, _, _, _ = env.step(P.NOOP_ACTION.copy())
        self.params = {"suite": suite, "task": task if isinstance(task, str) else int(task), "init_state": int(init)}
        self._t = 0
        return self._observe(obs)

    def _observe(self, obs: dict) -> Observation:
        images = {"front": P.resize(P.flip(obs["agentview_image"]), self.image_size)}
        if "robot0_eye_in_hand_image" in obs:
            images["wrist"] = P.resize(P.flip(obs["robot0_eye_in_hand_image"]), self.image_size)
        return Observation(images, P.proprio(obs), self.instruction)

    def step(self, action) -> tuple[Observation, bool, bool]:
        obs, _, done, _ = self.env.step(P.to_libero_action(action))
        self._t += 1
        success = bool(done)  # LIBERO's done is its success predicate
        return self._observe(obs), success, success or self._t >= self.max_steps

    def close(self) -> None:
        for e in self._envs.values():
            try:
                e.close()
            except Exception:
                pass
        self._envs.clear()


def make_libero_env(family: str = "libero", image_size: int = 224, env_seed: int = 7) -> LiberoEvalEnv:
    return LiberoEvalEnv(family, image_size, env_seed)
