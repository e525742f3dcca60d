"""`python collect.py`: scripted demos as a LeRobot v3.0 dataset, or the VQA corpus, per world.

    python collect.py n_episodes=100 out=PATH seed=0 overwrite=false     # kind=demos (default)
    python collect.py kind=vqa n_scenes=2000 out=PATH
    python collect.py benchmark=metaworld n_episodes=50 out=PATH         # Meta-World's scripted experts

Tabletop demos (`collect_demos`): the scripted expert runs in `TabletopEnv` (split=train) with
episode seeds ``seed * 1_000_003 + attempt``; only successful episodes are written, until
`n_episodes` are kept (at most `max_tries` attempts). Each kept step pairs the observation with the
action taken from it, or with `dart_noise` > 0 with the expert's action there while a noisy one is
executed (DART, below).

DART (Laskey et al., 2017, "DART: Noise Injection for Robust Imitation Learning"): clean demos only
visit states the expert's own actions lead to, so a policy that drifts off them (here: a gripper a
centimetre or two beside its target, where the locator's error puts it) has never seen the action
that corrects it. With `dart_noise` = sigma, the executed translation is the expert's plus
correlated Gaussian noise of std sigma metres of the controller's goal per step (an AR(1) process,
`DART_CORRELATION`), during the approach and the descent only (`DART_PHASES`: noise while holding
the object drops it and the episode is discarded); the recorded label is always the expert's own
action at the state reached, which corrects the drift. The noise is drawn from the episode's seed.

Re-grasp demos (`regrasp_fraction`): in that fraction of the episodes (drawn from each one's seed) the
expert first closes beside the target on purpose (`ScriptedExpert(miss=...)`, a distance drawn from
`MISS_RANGE`), and the episode is recorded from the step after that close: the demo starts with the
gripper closed on nothing beside the target and shows the expert noticing, reopening, going back and
finishing the task. The planned miss itself is never recorded, so no policy learns to miss; what it
learns is what to do after its own miss (a VLA whose locator is 2-3 cm off closes beside the target,
and clean demos show nothing after a close but a lift with the object in hand).

Meta-World demos (`collect_metaworld_demos`): episode i runs task i mod T on training goal ⌊i / T⌋
(mod 50) with the task's `metaworld.policies` expert; only successful episodes are written. Actions
and proprio are in the project convention (`sim/metaworld/env.py`), so the same DataModule and
policy train on them.

A summary is printed and saved as ``collect_summary.json`` in the dataset root. Every check of the
config runs before any simulation. The worlds live in `sim/`; the writing (LeRobot, VQA corpus) is
this floor's.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import time
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

SUMMARY_FILE = "collect_summary.json"
KINDS = ("demos", "vqa")
# Keys `conf/collect.yaml` defines; anything else (e.g. added with `+key=`) is a typo.
CONFIG_KEYS = {"kind", "benchmark", "n_episodes", "n_scenes", "out", "seed", "image_size", "overwrite", "max_steps",
               "max_tries", "heldout_fraction", "codec", "crf", "progress", "workers", "aim_noise", "dart_noise",
               "regrasp_fraction"}
EPISODE_SEED_STRIDE = 1_000_003
# DART's noise: only while the gripper goes to the grasp (ScriptedExpert.phase_name), where a policy's error
# costs the grasp; correlated from step to step (AR(1)) so that an offset persists over several steps, as a
# policy's own error does, instead of averaging out from one step to the next.
DART_PHASES = ("approach", "descend")
DART_CORRELATION = 0.9
# The planned miss' distance beside the target, across the finger-closing axis (m). On the expert alone
# (first 12 episode seeds): at 0.02 the close still grasps 9 of 12 (it centres the object), at 0.035 it
# misses 9 of 12; policies that fail here close 1.5-3 cm beside their target.
MISS_RANGE = (0.025, 0.04)


@dataclass
class ExpertEpisode:
    """One scripted-expert attempt; step t pairs the observation with the action taken from it."""

    seed: int
    success: bool
    states: np.ndarray  # [T, 8] proprio
    actions: np.ndarray  # [T, 7] float32, the expert's (with dart_noise, not the noisy ones executed)
    images: dict[str, np.ndarray]  # camera -> [T, H, W, 3] uint8; empty with keep_images=False
    regrasps: int = 0  # times the expert reopened and went back for the target
    skipped: int = 0  # steps of a planned miss run before the recording starts (not in the arrays)


def planned_miss(ep_seed: int, regrasp_fraction: float) -> float:
    """The distance the expert closes beside the target first in episode `ep_seed` (0: no planned miss)."""
    if regrasp_fraction <= 0:
        return 0.0
    rng = np.random.default_rng([int(ep_seed), 0x6E6A])  # its own stream: the other draws stay as they were
    chosen, d = rng.random() < regrasp_fraction, rng.uniform(*MISS_RANGE)
    return float(d) if chosen else 0.0


def run_expert_episode(env, ep_seed: int, keep_images: bool = True, aim_noise: float = 0.0,
                       dart_noise: float = 0.0, regrasp_fraction: float = 0.0) -> ExpertEpisode:
    """Reset `env` (a TabletopEnv) to `ep_seed` and let the scripted expert act until the episode ends
    (`aim_noise`: ScriptedExpert's off-target first hover point; `dart_noise`: DART's executed noise, m per
    step; `regrasp_fraction`: the chance of a planned miss, recorded from the step after it; the module
    docstring; all drawn from the episode's seed). `actions` are the expert's labels."""
    from anchoralign.sim.tabletop import ScriptedExpert
    from anchoralign.sim.tabletop.expert import POS_UNIT

    obs = env.reset(ep_seed)
    expert = ScriptedExpert(env, aim_noise=aim_noise, seed=ep_seed, miss=planned_miss(ep_seed, regrasp_fraction))
    # its own stream (not the expert's aim draw), so dart_noise=0 leaves every other draw as it was
    rng = np.random.default_rng([int(ep_seed), 0xDA27])
    drift = np.zeros(3)
    imgs: dict[str, list[np.ndarray]] = {c: [] for c in env.cfg.cameras} if keep_images else {}
    states, actions = [], []
    success = done = False
    skipped = 0
    while not done:
        a = np.asarray(expert.act(obs), dtype=np.float32)
        if expert.rehearsing_miss:  # the planned miss (this action included) is not recorded
            skipped += 1
        else:
            for c in imgs:
                imgs[c].append(obs.images[c])
            states.append(obs.proprio)
            actions.append(a)
        executed = a
        if dart_noise > 0 and expert.phase_name in DART_PHASES:
            rho = DART_CORRELATION
            drift = rho * drift + math.sqrt(1.0 - rho * rho) * rng.normal(0.0, dart_noise, 3)
            executed = a.copy()
            executed[:3] = np.clip(a[:3] + drift / POS_UNIT, -1.0, 1.0)
        obs, success, done, _ = env.step(executed)
    if not actions:  # the horizon ended during the planned miss: nothing to record
        return ExpertEpisode(int(ep_seed), False, np.zeros((0, len(obs.proprio)), np.float32),
                             np.zeros((0, 7), np.float32), {}, expert.regrasps, skipped)
    return ExpertEpisode(int(ep_seed), bool(success), np.stack(states), np.stack(actions),
                         {c: np.stack(v) for c, v in imgs.items()}, expert.regrasps, skipped)


class CollectConfigError(ValueError):
    """Bad collect input, raised before any simulation; the message says what to change."""


@dataclass
class CollectSummary:
    kind: str
    out: str
    episodes_tried: int
    episodes_kept: int
    expert_success_rate: float
    frames: int
    wall_time_s: float
    env_steps: int
    env_steps_per_s: float  # env.step incl. rendering both cameras, excluding encoding
    seed: int
    image_size: int
    kept_seeds: list[int] = field(default_factory=list)
    mean_episode_length: float = 0.0
    aim_noise: float = 0.0  # the expert's hover offset (m per axis; 0: straight to the target)
    dart_noise: float = 0.0  # DART's executed noise (m per step; 0: the expert's own actions are executed)
    regrasp_fraction: float = 0.0  # the share of episodes with a planned miss, recorded from after it
    regrasp_episodes: int = 0  # kept episodes in which the expert reopened and went back (planned or not)

    def table(self) -> str:
        rows = [("episodes tried", self.episodes_tried), ("episodes kept", self.episodes_kept),
                ("kept with a re-grasp", self.regrasp_episodes),
                ("expert success rate", f"{self.expert_success_rate:.1%}"), ("frames", self.frames),
                ("mean episode length", f"{self.mean_episode_length:.1f}"),
                ("env steps/s (2 cameras)", f"{self.env_steps_per_s:.1f}"),
                ("wall time", f"{self.wall_time_s:.1f} s"), ("dataset", self.out)]
        w = max(len(r[0]) for r in rows)
        return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def default_out(kind: str) -> Path:
    from anchoralign.paths import default_data_dir

    return default_data_dir() / ("tabletop" if kind == "demos" else "vqa")


def check_output_dir(out: str | Path | None, overwrite: bool, kind: str = "demos") -> Path:
    """Resolve `out` and make sure we may write there; raises CollectConfigError otherwise."""
    path = Path(out).expanduser().resolve() if out not in (None, "") else default_out(kind)
    if path.exists() and not path.is_dir():
        raise CollectConfigError(f"out={path} exists and is a file: choose a directory path for out=")
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        raise CollectConfigError(
            f"out={path} exists and is not empty: pass overwrite=true to replace it, or choose another out=")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=parent, prefix=".write-probe-")  # the writer's temp dir goes here
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        raise CollectConfigError(
            f"out={path} is not writable ({e.strerror or e}): choose an out= in a directory you can write") from e
    return path


def _positive_int(name: str, v: Any) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
        raise CollectConfigError(f"{name} must be a positive integer, got {v!r}: set e.g. {name}=50")
    return int(v)


_WORKER_ENV = None  # one env per collection worker process (spawned; MuJoCo contexts do not fork)
_WORKER_EXPERT: dict[str, float] = {}  # run_expert_episode's noise options in this worker


def _worker_init(image_size: int, max_steps: int, expert: dict[str, float]) -> None:
    global _WORKER_ENV, _WORKER_EXPERT
    import torch

    torch.set_num_threads(1)
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    _WORKER_ENV = TabletopEnv(TabletopConfig(image_size=image_size, max_steps=max_steps, split="train"))
    _WORKER_EXPERT = dict(expert)


def _worker_episode(ep_seed: int) -> tuple[ExpertEpisode, str]:
    ep = run_expert_episode(_WORKER_ENV, ep_seed, **_WORKER_EXPERT)
    return ep, _WORKER_ENV.instruction


def _episodes_in_order(env, seeds, workers: int, image_size: int, max_steps: int, expert: dict[str, float]):
    """(seed, episode, instruction) for `seeds` in order: here, or from `workers` processes that run
    ahead (each episode depends on its seed only, so the dataset is the same whatever `workers` is).
    `expert`: run_expert_episode's noise options."""
    if workers <= 1:
        for sd in seeds:
            ep = run_expert_episode(env, sd, **expert)
            yield sd, ep, env.instruction
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                             initargs=(image_size, max_steps, expert)) as pool:
        pending: list = []
        it = iter(seeds)
        for sd in it:  # keep 2 episodes per worker in flight, consume in seed order
            pending.append((sd, pool.submit(_worker_episode, sd)))
            if len(pending) < 2 * workers:
                continue
            sd0, fut = pending.pop(0)
            ep, instruction = fut.result()
            yield sd0, ep, instruction
        for sd0, fut in pending:
            ep, instruction = fut.result()
            yield sd0, ep, instruction


def collect_demos(n_episodes: int = 100, out: str | Path | None = None, seed: int = 0, image_size: int = 64,
                  overwrite: bool = False, max_steps: int = 150, max_tries: int | None = None,
                  codec: str = "av1", crf: int = 20, progress: bool = True, workers: int = 1,
                  aim_noise: float = 0.0, dart_noise: float = 0.0, regrasp_fraction: float = 0.0) -> CollectSummary:
    """Run the scripted expert and write its successful episodes as a LeRobot v3.0 dataset.

    `workers` > 1 runs the expert in that many processes (the parent encodes and writes); the kept
    episodes are the first `n_episodes` successes in seed order either way. `aim_noise` (m, per axis):
    the expert first hovers off the target by that much and corrects (sim/tabletop/expert.py).
    `dart_noise` (m per step): DART's noise on the executed approach and descent, labels clean (above).
    `regrasp_fraction`: the share of episodes recorded after a planned miss (above)."""
    n_episodes = _positive_int("n_episodes", n_episodes)
    workers = _positive_int("workers", workers)
    image_size = _positive_int("image_size", image_size)
    max_steps = _positive_int("max_steps", max_steps)
    max_tries = _positive_int("max_tries", max_tries) if max_tries is not None else 2 * n_episodes + 10
    if max_tries < n_episodes:
        raise CollectConfigError(f"max_tries={max_tries} < n_episodes={n_episodes}: raise max_tries or leave it null")
    if codec not in ("av1", "h264"):
        raise CollectConfigError(f"codec={codec!r}: use codec=av1 or codec=h264")
    if isinstance(aim_noise, bool) or not isinstance(aim_noise, (int, float)) or not 0 <= aim_noise <= 0.1:
        raise CollectConfigError(f"aim_noise is the expert's hover offset in metres per axis, 0 to 0.1; got "
                                 f"{aim_noise!r}: set e.g. aim_noise=0.02")
    if isinstance(dart_noise, bool) or not isinstance(dart_noise, (int, float)) or not 0 <= dart_noise <= 0.05:
        raise CollectConfigError(f"dart_noise is the std of DART's executed noise in metres per step, 0 to 0.05; "
                                 f"got {dart_noise!r}: set e.g. dart_noise=0.01")
    if (isinstance(regrasp_fraction, bool) or not isinstance(regrasp_fraction, (int, float))
            or not 0 <= regrasp_fraction <= 1):
        raise CollectConfigError(f"regrasp_fraction is the share of episodes recorded after a planned miss, 0 to 1; "
                                 f"got {regrasp_fraction!r}: set e.g. regrasp_fraction=0.25")
    path = check_output_dir(out, overwrite)

    # Heavy imports only now: bad input above fails in milliseconds.
    from tqdm.auto import tqdm

    from anchoralign.data.lerobot.layout import IMAGE_PREFIX
    from anchoralign.data.lerobot.writer import LeRobotWriter
    from anchoralign.sim.tabletop import TabletopConfig, TabletopEnv

    t_start = time.perf_counter()
    env_cfg = TabletopConfig(image_size=image_size, max_steps=max_steps, split="train")
    # with worker processes the parent only encodes and writes: no simulator (or GL context) here
    env = TabletopEnv(env_cfg) if workers == 1 else None
    cams = {IMAGE_PREFIX + c: (image_size, image_size) for c in env_cfg.cameras}
    tried = kept = steps = frames = regrasped = 0
    sim_time = 0.0
    kept_seeds: list[int] = []
    seeds = (seed * EPISODE_SEED_STRIDE + k for k in range(max_tries))
    try:
        with LeRobotWriter(path, cams, fps=env_cfg.control_freq, codec=codec, crf=crf, overwrite=overwrite) as w, \
                tqdm(total=n_episodes, desc="collect demos", unit="ep", disable=not progress) as bar:
            t0 = time.perf_counter()
            expert = {"aim_noise": float(aim_noise), "dart_noise": float(dart_noise),
                      "regrasp_fraction": float(regrasp_fraction)}
            for ep_seed, ep, instruction in _episodes_in_order(env, seeds, workers, image_size, max_steps, expert):
                tried += 1
                steps += len(ep.actions) + ep.skipped
                sim_time += time.perf_counter() - t0
                if ep.success:
                    w.add_episode(instruction, ep.states, ep.actions,
                                  {IMAGE_PREFIX + c: v for c, v in ep.images.items()})
                    kept += 1
                    frames += len(ep.actions)
                    regrasped += ep.regrasps > 0
                    kept_seeds.append(ep_seed)
                    bar.update(1)
                bar.set_postfix(tried=tried, success=f"{kept / tried:.0%}")
                if kept == n_episodes:
                    break
                t0 = time.perf_counter()
            if kept == 0:
                raise RuntimeError(f"the expert failed all {tried} episodes; nothing written to {path}")
            if kept < n_episodes:
                print(f"warning: kept only {kept}/{n_episodes} episodes after max_tries={max_tries} attempts")
    finally:
        if env is not None:
            env.close()
    summary = CollectSummary(
        kind="demos", out=str(path), episodes_tried=tried, episodes_kept=kept,
        expert_success_rate=kept / tried, frames=frames, wall_time_s=time.perf_counter() - t_start,
        env_steps=steps, env_steps_per_s=steps / max(sim_time, 1e-9), seed=int(seed), image_size=image_size,
        kept_seeds=kept_seeds, mean_episode_length=frames / kept, aim_noise=float(aim_noise),
        dart_noise=float(dart_noise), regrasp_fraction=float(regrasp_fraction), regrasp_episodes=regrasped)
    (path / SUMMARY_FILE).write_text(json.dumps(asdict(summary), indent=2))
    return summary


def collect_metaworld_demos(n_episodes: int = 50, out: str | Path | None = None, tasks: Sequence[str] | None = None,
                            seed: int = 0, image_size: int = 64, overwrite: bool = False, max_steps: int = 150,
                            max_tries: int | None = None, camera: str = "corner2", codec: str = "av1",
                            crf: int = 20, progress: bool = True) -> dict:
    """Meta-World demos from its scripted experts (`tasks`: MT10 by default) as a LeRobot v3.0 dataset."""
    from anchoralign.sim.metaworld.tasks import MT10

    tasks = tuple(MT10 if tasks is None else tasks)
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
    from anchoralign.sim.metaworld.env import N_GOALS, MetaWorldEvalConfig, MetaWorldEvalEnv
    from anchoralign.sim.perturbations.base import EpisodeSpec

    env = MetaWorldEvalEnv(MetaWorldEvalConfig(image_size=image_size, max_steps=max_steps, camera=camera, seed=seed),
                           tasks=tasks)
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
    (path / SUMMARY_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def collect_vqa_corpus(n_scenes: int, out: str | Path | None = None, seed: int = 0, image_size: int = 64,
                       heldout_fraction: float = 0.1, overwrite: bool = False, progress: bool = True,
                       workers: int = 1) -> Any:
    """Validate, then hand over to the world's VQA renderer (`anchoralign.data.vqa.collect_vqa`)."""
    n_scenes = _positive_int("n_scenes", n_scenes)
    image_size = _positive_int("image_size", image_size)
    workers = _positive_int("workers", workers)
    if not 0 <= float(heldout_fraction) < 1:
        raise CollectConfigError(f"heldout_fraction must be in [0, 1), got {heldout_fraction}")
    path = check_output_dir(out, overwrite, kind="vqa")
    from anchoralign.data.vqa import collect_vqa

    t0 = time.perf_counter()
    result = collect_vqa(n_scenes=n_scenes, out=path, seed=seed, image_size=image_size,
                         heldout_fraction=heldout_fraction, overwrite=overwrite, progress=progress, workers=workers)
    summary = {"kind": "vqa", "out": str(path), "n_scenes": n_scenes, "wall_time_s": time.perf_counter() - t0}
    if is_dataclass(result):
        summary["result"] = asdict(result)
    elif isinstance(result, Mapping):
        summary["result"] = dict(result)
    if path.is_dir() and not (path / SUMMARY_FILE).exists():
        (path / SUMMARY_FILE).write_text(json.dumps(summary, indent=2, default=str))
    return summary


def run_collect(cfg: Mapping[str, Any]) -> Any:
    """The body of `collect.py`: check the config, dispatch on `kind`, print the summary."""
    cfg = dict(cfg)
    unknown = sorted(set(cfg) - CONFIG_KEYS)
    if unknown:
        raise CollectConfigError(f"unknown collect option(s) {unknown}: valid options are {sorted(CONFIG_KEYS)}")
    kind = cfg.get("kind", "demos")
    # `benchmark` is the conf/benchmark group node (the world that eval.py scores in), or its name.
    bench = cfg.get("benchmark") or {"name": "tabletop"}
    bench = dict(bench) if isinstance(bench, Mapping) else {"name": str(bench)}
    name = bench.get("name", "tabletop")
    if name not in ("tabletop", "metaworld"):
        raise CollectConfigError(f"benchmark={name!r}: demos come from benchmark=tabletop (the embedded world) "
                                 "or benchmark=metaworld (Meta-World's scripted experts)")
    if name == "metaworld":
        for key in ("aim_noise", "dart_noise", "regrasp_fraction"):
            if cfg.get(key):
                raise CollectConfigError(f"{key} is the tabletop expert's (sim/tabletop/expert.py, data/collect.py): "
                                         f"Meta-World's experts have none; drop {key}")
        if kind != "demos":
            raise CollectConfigError("benchmark=metaworld collects action demos only: drop kind=vqa")
        env = dict(bench.get("env") or {})
        s = collect_metaworld_demos(n_episodes=cfg.get("n_episodes", 50), out=cfg.get("out"),
                                    tasks=bench.get("suites") or None, camera=env.get("camera", "corner2"),
                                    seed=cfg.get("seed", 0), image_size=cfg.get("image_size", 64),
                                    overwrite=bool(cfg.get("overwrite", False)), max_steps=cfg.get("max_steps", 150),
                                    max_tries=cfg.get("max_tries"), codec=cfg.get("codec", "av1"),
                                    crf=cfg.get("crf", 20), progress=bool(cfg.get("progress", True)))
        print(json.dumps(s, indent=2, default=str))
        return s
    if kind == "demos":
        s = collect_demos(n_episodes=cfg.get("n_episodes", 100), out=cfg.get("out"), seed=cfg.get("seed", 0),
                          image_size=cfg.get("image_size", 64), overwrite=bool(cfg.get("overwrite", False)),
                          max_steps=cfg.get("max_steps", 150), max_tries=cfg.get("max_tries"),
                          codec=cfg.get("codec", "av1"), crf=cfg.get("crf", 20),
                          progress=bool(cfg.get("progress", True)), workers=cfg.get("workers", 1),
                          aim_noise=cfg.get("aim_noise", 0.0), dart_noise=cfg.get("dart_noise", 0.0),
                          regrasp_fraction=cfg.get("regrasp_fraction", 0.0))
        print(s.table())
        return s
    if kind == "vqa":
        s = collect_vqa_corpus(n_scenes=cfg.get("n_scenes", 2000), out=cfg.get("out"), seed=cfg.get("seed", 0),
                               image_size=cfg.get("image_size", 64),
                               heldout_fraction=cfg.get("heldout_fraction", 0.1),
                               overwrite=bool(cfg.get("overwrite", False)), progress=bool(cfg.get("progress", True)),
                               workers=cfg.get("workers", 1))
        print(json.dumps(s, indent=2, default=str))
        return s
    raise CollectConfigError(f"kind={kind!r}: use kind=demos (scripted action demos) or kind=vqa (VQA corpus)")
