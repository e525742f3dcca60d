"""CALVIN ABC→D chains as an evaluation env: one "episode" is one chain of 5 subtasks.

A chain's steps run through `step()`; when a subtask succeeds the next instruction takes over and
`consume_policy_reset()` tells the runner to reset the policy (CALVIN calls model.reset() per
subtask). The episode succeeds when all 5 are done; `params["completed"]` feeds SR@k and the average
length. All calls into CALVIN go through a backend, so the protocol is tested here with a fake.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from anchoralign.sim.perturbations.base import EpisodeSpec

from . import protocol as P

INSTALL = ("CALVIN: git clone --recurse-submodules https://github.com/mees/calvin && cd calvin && sh install.sh, "
           "then download the task_ABC_D dataset (its validation/ folder is env D) and pass dataset_path=")


class CalvinBackend(Protocol):
    def sequences(self, n: int) -> list[tuple[Any, tuple[str, ...]]]: ...  # (initial_state, 5 subtasks)
    def reset(self, initial_state: Any) -> dict: ...  # obs dict: rgb_static, rgb_gripper, robot_obs
    def step(self, action: np.ndarray) -> dict: ...
    def info(self) -> Any: ...
    def completed(self, start_info: Any, info: Any, subtask: str) -> bool: ...
    def annotation(self, subtask: str) -> str: ...


class RealCalvinBackend:
    def __init__(self, dataset_path: str | None):
        try:
            from calvin_agent.evaluation.multistep_sequences import get_sequences
            from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
        except Exception as e:
            raise ImportError(f"benchmark 'calvin' needs the calvin packages ({type(e).__name__}: {e}). Install {INSTALL}") from e
        if not dataset_path:
            raise ValueError(f"calvin needs dataset_path= (the task_ABC_D dataset). {INSTALL}")
        import hydra
        from omegaconf import OmegaConf
        from pathlib import Path

        val = Path(dataset_path) / "validation"
        conf = Path(__import__("calvin_agent").__file__).parents[1] / "conf"
        render = OmegaConf.load(val / ".hydra" / "merged_config.yaml")
        self._env = hydra.utils.instantiate(render.env, show_gui=False, use_vr=False, use_scene_info=True)
        tasks = OmegaConf.load(conf / "callbacks/rollout/tasks/new_playtable_tasks.yaml")
        self._oracle = hydra.utils.instantiate(tasks)
        self._ann = OmegaConf.load(conf / "annotations/new_playtable_validation.yaml")
        self._get_sequences, self._state = get_sequences, get_env_state_for_initial_condition

    def sequences(self, n):
        return self._get_sequences(n)

    def reset(self, initial_state):
        robot_obs, scene_obs = self._state(initial_state)
        return self._env.reset(robot_obs=robot_obs, scene_obs=scene_obs)

    def step(self, action):
        obs, _, _, _ = self._env.step(action)
        return obs

    def info(self):
        return self._env.get_info()

    def completed(self, start_info, info, subtask):
        return len(self._oracle.get_task_info_for_set(start_info, info, {subtask})) > 0

    def annotation(self, subtask):
        return self._ann[subtask][0]


@dataclass
class Observation:
    images: dict[str, np.ndarray]
    proprio: np.ndarray
    instruction: str


class CalvinEvalEnv:
    def __init__(self, backend: CalvinBackend | None = None, dataset_path: str | None = None,
                 num_sequences: int = P.NUM_SEQUENCES, ep_len: int = P.EP_LEN):
        self.backend = backend if backend is not None else RealCalvinBackend(dataset_path)
        self.ep_len = int(ep_len)
        self.max_steps = P.CHAIN_LEN * self.ep_len
        self._sequences = self.backend.sequences(num_sequences)
        self.params: dict[str, Any] = {}
        self._reset_policy = False

    def reset_episode(self, spec: EpisodeSpec) -> Observation:
        if spec.episode >= len(self._sequences):
            raise IndexError(f"chain {spec.episode} asked, only {len(self._sequences)} sequences")
        state, subtasks = self._sequences[spec.episode]
        self.subtasks = tuple(subtasks)
        obs = self.backend.reset(state)
        self.k, self.t_sub = 0, 0
        self.start_info = self.backend.info()
        self.params = {"subtasks": list(self.subtasks), "completed": 0}
        self._reset_policy = False
        return self._observe(obs)

    @property
    def instruction(self) -> str:
        return self.backend.annotation(self.subtasks[min(self.k, len(self.subtasks) - 1)])

    def _observe(self, obs: dict) -> Observation:
        ro = np.asarray(obs["robot_obs"], dtype=np.float64)
        proprio = np.concatenate([ro[:3], P.euler_to_axisangle(ro[3:6]), [ro[6] / 2, ro[6] / 2]]).astype(np.float32)
        images = {"front": np.asarray(obs["rgb_obs"]["rgb_static"]) if "rgb_obs" in obs else np.asarray(obs["rgb_static"])}
        wrist = obs["rgb_obs"].get("rgb_gripper") if "rgb_obs" in obs else obs.get("rgb_gripper")
        if wrist is not None:
            images["wrist"] = np.asarray(wrist)
        return Observation(images, proprio, self.instruction)

    def step(self, action) -> tuple[Observation, bool, bool]:
        obs = self.backend.step(P.to_calvin_action(action))
        self.t_sub += 1
        info = self.backend.info()
        if self.backend.completed(self.start_info, info, self.subtasks[self.k]):
            self.k += 1
            self.params["completed"] = self.k
            self.t_sub, self.start_info = 0, info  # the env is not reset; the next subtask starts here
            if self.k == len(self.subtasks):
                return self._observe(obs), True, True
            self._reset_policy = True
        elif self.t_sub >= self.ep_len:
            return self._observe(obs), False, True  # the chain stops at its first failure
        return self._observe(obs), False, False

    def consume_policy_reset(self) -> bool:
        r, self._reset_policy = self._reset_policy, False
        return r

    def close(self) -> None:
        pass


def make_calvin_env(dataset_path: str | None = None, num_sequences: int = P.NUM_SEQUENCES) -> CalvinEvalEnv:
    return CalvinEvalEnv(dataset_path=dataset_path, num_sequences=num_sequences)
