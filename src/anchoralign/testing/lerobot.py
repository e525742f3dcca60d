"""Synthetic LeRobot datasets (random vectors + generated video) for tests and benchmarks.

Frames are smooth (a gradient background and a moving coloured square whose position
encodes the frame index), so lossy codecs keep pixel errors small while a frame decoded
at the wrong timestamp is far off.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchoralign.data.lerobot import layout as L
from anchoralign.data.lerobot.writer import LeRobotWriter


@dataclass
class SyntheticEpisode:
    task: str
    states: np.ndarray  # [T, 8]
    actions: np.ndarray  # [T, 7]
    images: dict[str, np.ndarray]  # LeRobot key -> uint8 [T, H, W, 3]


def synthetic_frames(T: int, h: int, w: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    base = np.stack([xx / w * 160 + 40, yy / h * 160 + 40, np.full_like(xx, 90 + 60 * rng.random())], -1)
    colour = rng.integers(0, 256, 3)
    side = max(4, h // 4)
    frames = np.repeat(base[None], T, 0)
    for t in range(T):
        x0 = int((t * 3 + seed) % max(1, w - side))
        y0 = int((t * 2 + 2 * seed) % max(1, h - side))
        frames[t, y0:y0 + side, x0:x0 + side] = colour
    return frames.clip(0, 255).astype(np.uint8)


def synthetic_episodes(n_episodes: int, image_size: int = 32, lengths: tuple[int, int] = (12, 30),
                       seed: int = 0, cameras: tuple[str, ...] = ("front", "wrist"),
                       action_dim: int = 7) -> list[SyntheticEpisode]:
    rng = np.random.default_rng(seed)
    eps = []
    for e in range(n_episodes):
        T = int(rng.integers(lengths[0], lengths[1] + 1))
        actions = rng.uniform(-1, 1, (T, action_dim)).astype(np.float32)
        actions[:, -1] = (rng.random(T) > 0.5).astype(np.float32)  # gripper in {0, 1}
        states = rng.normal(0, 0.3, (T, 8)).astype(np.float32)
        images = {L.IMAGE_PREFIX + c: synthetic_frames(T, image_size, image_size, seed * 1000 + e * 10 + i)
                  for i, c in enumerate(cameras)}
        eps.append(SyntheticEpisode(f"task number {e % 3}", states, actions, images))
    return eps


def write_synthetic_dataset(root: str | Path, n_episodes: int = 4, image_size: int = 32,
                            lengths: tuple[int, int] = (12, 30), seed: int = 0, codec: str = "av1",
                            crf: int = 20, fps: int = 20, action_dim: int = 7,
                            overwrite: bool = False) -> list[SyntheticEpisode]:
    """Write a v3.0 dataset of synthetic episodes; returns the ground truth."""
    eps = synthetic_episodes(n_episodes, image_size, lengths, seed, action_dim=action_dim)
    cams = {k: (image_size, image_size) for k in eps[0].images}
    with LeRobotWriter(root, cams, fps=fps, action_dim=action_dim, codec=codec, crf=crf,
                       overwrite=overwrite) as w:
        for ep in eps:
            w.add_episode(ep.task, ep.states, ep.actions, ep.images)
    return eps


def write_synthetic_v21(root: str | Path, n_episodes: int = 3, image_size: int = 32,
                        lengths: tuple[int, int] = (12, 30), seed: int = 0, codec: str = "h264",
                        fps: int = 20) -> list[SyntheticEpisode]:
    """Write a v2.1-layout dataset (one parquet and one mp4 per episode, JSON-lines metadata)."""
    root = Path(root)
    eps = synthetic_episodes(n_episodes, image_size, lengths, seed)
    cams = {k: (image_size, image_size) for k in eps[0].images}
    offset = 0
    ep_lines, tasks = [], {}
    for e, ep in enumerate(eps):
        # Each v2.1 episode is its own one-episode v3 set; move its files into the v2.1 places.
        tmp = root / f"_ep{e}"
        with LeRobotWriter(tmp, cams, fps=fps, codec=codec) as w:
            w.add_episode(ep.task, ep.states, ep.actions, ep.images)
        t = pq.read_table(tmp / L.DATA_PATH.format(chunk_index=0, file_index=0))
        ti = tasks.setdefault(ep.task, len(tasks))
        n = len(t)
        t = t.set_column(t.schema.get_field_index("episode_index"), "episode_index",
                         pa.array(np.full(n, e, np.int64)))
        t = t.set_column(t.schema.get_field_index("index"), "index",
                         pa.array(np.arange(offset, offset + n, dtype=np.int64)))
        t = t.set_column(t.schema.get_field_index("task_index"), "task_index",
                         pa.array(np.full(n, ti, np.int64)))
        dp = root / f"data/chunk-000/episode_{e:06d}.parquet"
        dp.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(t, dp)
        for key in cams:
            vp = root / f"videos/chunk-000/{key}/episode_{e:06d}.mp4"
            vp.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(tmp / L.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)), vp)
        info = json.loads((tmp / L.INFO_PATH).read_text())
        shutil.rmtree(tmp)
        ep_lines.append({"episode_index": e, "tasks": [ep.task], "length": n})
        offset += n
    (root / "meta").mkdir(parents=True, exist_ok=True)
    (root / L.V21_EPISODES_PATH).write_text("".join(json.dumps(x) + "\n" for x in ep_lines))
    (root / L.V21_TASKS_PATH).write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                 for t, i in tasks.items()))
    for k in ("data_files_size_in_mb", "video_files_size_in_mb"):
        info.pop(k)
    info.update({
        "codebase_version": "v2.1", "total_episodes": n_episodes, "total_frames": offset,
        "total_tasks": len(tasks), "total_chunks": 1, "total_videos": n_episodes * len(cams),
        "splits": {"train": f"0:{n_episodes}"},
        "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
    })
    (root / L.INFO_PATH).write_text(json.dumps(info, indent=4))
    return eps
