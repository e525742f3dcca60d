"""Meta-World demos from its scripted experts, as a LeRobot v3.0 dataset (the tabletop's writer).

Episode i runs task i mod T on training goal ⌊i / T⌋ (mod 50) with the task's `metaworld.policies`
expert; only successful episodes are written. Actions and proprio are in the project convention
(`env.py`), so the same DataModule and policy train on them.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .tasks import MT10


def collect_metaworld_demos(n_episodes: int = 50, out: str | Path | None = None, tasks: Sequence[str] = MT10,
                            seed: int = 0, image_size: int = 64, overwrite: bool = False, max_steps: int = 150,
                            max_tries: int | None = None, camera: str = "corner2", codec: str = "av1",
                            crf: int = 20, progress: bool = True) -> dict:
    from anchoralign.data.collect import _positive_int, check_output_dir

    n_episodes = _positive_int("n_episodes", n_episodes)
    max_tries = _positive_int("max_tries", max_tries) if max_tries is not None else 2 * n_episodes + 10
    if not tasks:
        raise ValueError("collect_metaworld_demos needs at least one task")
    if out in (None, ""):
        from anchoralign.paths import default_data_dir

        out = default_data_dir() / "metaworld"
    path = check_output_dir(out, overwrite)

    from tqdm.auto import tqdm

    from anchoralign.data.lerobot.layout import IMAGE_PREFIX
    from anchoralign.data.lerobot.writer import LeRobotWriter
    from anchoralign.sim.perturbations.base import EpisodeSpec

    from .env import N_GOALS, MetaWorldEvalConfig, MetaWorldEvalEnv

    env = MetaWorldEvalEnv(MetaWorldEvalConfig(image_size=image_size, max_steps=max_steps, camera=camera, seed=seed),
                           tasks=tuple(tasks))
    expert = env.make_expert()
    cams = {IMAGE_PREFIX + c: (image_size, image_size) for c in ("front", "wrist")}
    tried = kept = frames = 0
    per_task: dict[str, list[int]] = {t: [0, 0] for t in tasks}
    t0 = time.perf_counter()
    try:
        with LeRobotWriter(path, cams, fps=80, codec=codec, crf=crf, overwrite=overwrite) as w, \
                tqdm(total=n_episodes, desc="collect metaworld", unit="ep", disable=not progress) as bar:
            while kept < n_episodes and tried < max_tries:
                task = tasks[tried % len(tasks)]
                goal = (tried // len(tasks)) % N_GOALS
                tried += 1
                obs = env.reset_episode(EpisodeSpec(task, "clean", 0, goal, seed))
                imgs = {"front": [], "wrist": []}
                states, actions = [], []
                success = done = False
                while not done:
                    a = expert.act_chunk(obs)[0]
                    for c in imgs:
                        imgs[c].append(obs.images[c])
                    states.append(obs.proprio)
                    actions.append(a)
                    obs, success, done = env.step(a)
                per_task[task][0] += 1
                if success:
                    w.add_episode(env.instruction, np.stack(states), np.stack(actions),
                                  {IMAGE_PREFIX + c: np.stack(v) for c, v in imgs.items()})
                    kept += 1
                    frames += len(actions)
                    per_task[task][1] += 1
                    bar.update(1)
                bar.set_postfix(tried=tried, success=f"{kept / tried:.0%}")
            if kept == 0:
                raise RuntimeError(f"the Meta-World experts failed all {tried} episodes; nothing written to {path}")
    finally:
        env.close()
    summary = {"kind": "metaworld", "out": str(path), "episodes_tried": tried, "episodes_kept": kept,
               "expert_success_rate": kept / tried, "frames": frames, "wall_time_s": time.perf_counter() - t0,
               "per_task_success": {t: (k / n if n else None) for t, (n, k) in per_task.items()}}
    (path / "collect_summary.json").write_text(json.dumps(summary, indent=2))
    return summary
