"""Write a LeRobotDataset v3.0 (one data file, one mp4 per camera, episodes concatenated).

Everything is written into a temporary sibling directory and renamed onto the target at
`finalize()`, so an interrupted collection never leaves a directory that looks like a
complete dataset (no `meta/info.json` appears at the target before the last step).

Video: AV1 through libsvtav1 (LeRobot's default codec, decoded by PyAV's libdav1d) or
H.264 through libx264, `g=2` (a keyframe every 2 frames so seeks are cheap), yuv420p.
Default CRF is 20, below LeRobot's 30: our frames are 64x64 and the target object is a
few pixels wide, so its colour must survive compression.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchoralign.data.lerobot import layout as L

CODECS = {"av1": "libsvtav1", "h264": "libx264"}
# Image stats are computed on a subsample of frames (as LeRobot does): every frame of a
# 50-episode set would be ~30M values per channel for quantiles nobody normalises with.
MAX_STAT_FRAMES_PER_EPISODE = 20


def feature_stats(x: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's per-feature stats over axis 0 (exact quantiles, numpy 'linear')."""
    x = np.asarray(x, dtype=np.float64)
    out = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    qs = np.quantile(x, list(L.QUANTILES.values()), axis=0)
    for name, q in zip(L.QUANTILES, qs):
        out[name] = q
    return out


def image_stats(frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per-channel stats of uint8 [N, H, W, 3] frames on [0, 1] floats, shaped (3, 1, 1)."""
    st = feature_stats(frames.reshape(-1, 3).astype(np.float32) / 255.0)
    out = {k: v.reshape(3, 1, 1) for k, v in st.items() if k != "count"}
    out["count"] = np.array([frames.shape[0]], dtype=np.int64)  # LeRobot counts images, not pixels
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list]]:
    return {f: {k: np.asarray(v).tolist() for k, v in s.items()} for f, s in stats.items()}


def _remove_stale_temp_dirs(root: Path) -> None:
    """Delete `.<name>.tmp-<pid>-*` dirs left by writers that were killed (their pid is gone)."""
    for p in root.parent.glob(f".{root.name}.tmp-*"):
        try:
            pid = int(p.name.rsplit(".tmp-", 1)[1].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (ValueError, IndexError, PermissionError):
            continue


@dataclass
class _VideoStream:
    container: Any
    stream: Any
    n_frames: int = 0


@dataclass
class _Episode:
    index: int
    task: str
    length: int
    from_index: int
    from_frame: dict[str, int] = field(default_factory=dict)  # per camera: first frame in its mp4
    stats: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)


class LeRobotWriter:
    """Append episodes, then `finalize()`. Use as a context manager to clean up on error.

    `cameras` maps LeRobot video keys (e.g. ``observation.images.front``) to ``(H, W)``.
    """

    def __init__(
        self,
        root: str | Path,
        cameras: dict[str, tuple[int, int]],
        fps: int = 20,
        state_dim: int = 8,
        action_dim: int = 7,
        robot_type: str = "panda",
        codec: str = "av1",
        crf: int = 20,
        overwrite: bool = False,
        state_names: list[str] | None = None,
        action_names: list[str] | None = None,
    ):
        if codec not in CODECS:
            raise ValueError(f"codec must be one of {sorted(CODECS)}, got {codec!r}")
        self.root = Path(root).resolve()
        if self.root.exists() and any(self.root.iterdir()) and not overwrite:
            raise FileExistsError(f"{self.root} exists and is not empty: pass overwrite=true to replace it")
        self.overwrite = overwrite
        self.cameras = dict(cameras)
        self.fps = int(fps)
        self.state_dim, self.action_dim = state_dim, action_dim
        self.robot_type = robot_type
        self.codec = codec
        self.crf = int(crf)
        self.state_names = state_names if state_names is not None else (
            L.STATE_NAMES if state_dim == 8 else None)
        self.action_names = action_names if action_names is not None else (
            L.ACTION_NAMES if action_dim == 7 else None)
        self.root.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_temp_dirs(self.root)
        self.tmp = self.root.parent / f".{self.root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.tmp.mkdir()
        self._videos: dict[str, _VideoStream] = {}
        self._episodes: list[_Episode] = []
        self._tasks: dict[str, int] = {}
        self._cols: dict[str, list[np.ndarray]] = {k: [] for k in (
            L.STATE_KEY, L.ACTION_KEY, "timestamp", "frame_index", "episode_index", "index", "task_index")}
        self._img_samples: dict[str, list[np.ndarray]] = {k: [] for k in self.cameras}
        self._n_frames = 0
        self._done = False

    # ----------------------------------------------------------------- encoding
    @property
    def encoder_options(self) -> dict[str, Any]:
        opts: dict[str, Any] = {"g": 2, "crf": self.crf}
        if self.codec == "av1":
            opts["preset"] = 12
        return opts

    def _open_video(self, key: str) -> _VideoStream:
        import av

        os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its config banner otherwise
        h, w = self.cameras[key]
        path = self.tmp / L.VIDEO_PATH.format(video_key=key, chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        container = av.open(str(path), mode="w")
        stream = container.add_stream(CODECS[self.codec], rate=self.fps)
        stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
        stream.codec_context.gop_size = 2
        opts = {"crf": str(self.crf)}
        if self.codec == "av1":
            opts["preset"] = "12"
        stream.options = opts
        return _VideoStream(container, stream)

    def _encode(self, key: str, frames: np.ndarray) -> int:
        import av

        vs = self._videos.get(key) or self._videos.setdefault(key, self._open_video(key))
        first = vs.n_frames
        for f in frames:
            vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")
            vf.pts = vs.n_frames  # time base 1/fps: the frame's time is exactly n / fps
            vs.n_frames += 1
            for packet in vs.stream.encode(vf):
                vs.container.mux(packet)
        return first

    # ----------------------------------------------------------------- episodes
    def add_episode(self, task: str, states: np.ndarray, actions: np.ndarray, images: dict[str, np.ndarray]) -> int:
        """Append one episode; `images[key]` is uint8 [T, H, W, 3]. Returns its episode index."""
        if self._done:
            raise RuntimeError("writer already finalized")
        states = np.asarray(states, dtype=np.float32)
        actions = np.asarray(actions, dtype=np.float32)
        T = len(actions)
        if T == 0:
            raise ValueError("an episode needs at least one frame")
        if states.shape != (T, self.state_dim) or actions.shape != (T, self.action_dim):
            raise ValueError(f"states {states.shape} / actions {actions.shape}: expected "
                             f"({T}, {self.state_dim}) / ({T}, {self.action_dim})")
        if not (np.isfinite(states).all() and np.isfinite(actions).all()):
            raise ValueError("states/actions contain NaN or inf; refusing to write them")
        if set(images) != set(self.cameras):
            raise ValueError(f"images for cameras {sorted(images)}, writer has {sorted(self.cameras)}")
        ep_idx = len(self._episodes)
        task_idx = self._tasks.setdefault(task, len(self._tasks))
        ep = _Episode(ep_idx, task, T, self._n_frames)
        for key, frames in images.items():
            h, w = self.cameras[key]
            if frames.dtype != np.uint8 or frames.shape != (T, h, w, 3):
                raise ValueError(f"{key}: frames {frames.dtype} {frames.shape}, expected uint8 ({T}, {h}, {w}, 3)")
            ep.from_frame[key] = self._encode(key, frames)
            step = max(1, T // MAX_STAT_FRAMES_PER_EPISODE)
            self._img_samples[key].append(frames[::step])
        cols = {
            L.STATE_KEY: states,
            L.ACTION_KEY: actions,
            "timestamp": (np.arange(T) / self.fps).astype(np.float32),
            "frame_index": np.arange(T, dtype=np.int64),
            "episode_index": np.full(T, ep_idx, dtype=np.int64),
            "index": np.arange(self._n_frames, self._n_frames + T, dtype=np.int64),
            "task_index": np.full(T, task_idx, dtype=np.int64),
        }
        for k, v in cols.items():
            self._cols[k].append(v)
            ep.stats[k] = feature_stats(v if v.ndim == 2 else v[:, None])
        self._episodes.append(ep)
        self._n_frames += T
        return ep_idx

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    # ----------------------------------------------------------------- finalize
    def _features(self) -> dict[str, Any]:
        feats: dict[str, Any] = {}
        for key, (h, w) in self.cameras.items():
            feats[key] = L.video_feature(h, w, self.fps, self.codec, self.encoder_options)
        feats[L.STATE_KEY] = L.vector_feature(self.state_dim, self.state_names, self.fps)
        feats[L.ACTION_KEY] = L.vector_feature(self.action_dim, self.action_names, self.fps)
        for k, v in L.INDEX_FEATURES.items():
            feats[k] = dict(v, fps=self.fps)
        return feats

    def _write_data(self, feats: dict[str, Any]) -> None:
        arrays, names = [], []
        for k in (L.STATE_KEY, L.ACTION_KEY, "timestamp", "frame_index", "episode_index", "index", "task_index"):
            v = np.concatenate(self._cols[k])
            t = L.arrow_type(feats[k])
            if v.ndim == 2:
                arr = pa.FixedSizeListArray.from_arrays(pa.array(v.reshape(-1), type=t.value_type), type=t)
            else:
                arr = pa.array(v, type=t)
            arrays.append(arr)
            names.append(k)
        path = self.tmp / L.DATA_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.Table.from_arrays(arrays, names=names), path, compression="snappy")

    def _write_tasks(self) -> None:
        tasks = sorted(self._tasks, key=self._tasks.get)
        table = pa.table({"task": pa.array(tasks, pa.string()),
                          "task_index": pa.array([self._tasks[t] for t in tasks], pa.int64())})
        # pandas metadata: LeRobot reads this file with pandas, which restores `task` as the index.
        pandas_meta = {
            "index_columns": ["task"], "column_indexes": [],
            "columns": [
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None}],
            "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
        table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
        pq.write_table(table, self.tmp / L.TASKS_PATH)

    def _write_episodes(self) -> None:
        cols: dict[str, list] = {k: [] for k in ("episode_index", "tasks", "length", "data/chunk_index",
                                                 "data/file_index", "dataset_from_index", "dataset_to_index")}
        for key in self.cameras:
            for s in ("chunk_index", "file_index", "from_timestamp", "to_timestamp"):
                cols[f"videos/{key}/{s}"] = []
        cols["meta/episodes/chunk_index"], cols["meta/episodes/file_index"] = [], []
        stat_cols: dict[str, list] = {}
        for ep in self._episodes:
            cols["episode_index"].append(ep.index)
            cols["tasks"].append([ep.task])
            cols["length"].append(ep.length)
            cols["data/chunk_index"].append(0)
            cols["data/file_index"].append(0)
            cols["dataset_from_index"].append(ep.from_index)
            cols["dataset_to_index"].append(ep.from_index + ep.length)
            for key in self.cameras:
                cols[f"videos/{key}/chunk_index"].append(0)
                cols[f"videos/{key}/file_index"].append(0)
                cols[f"videos/{key}/from_timestamp"].append(ep.from_frame[key] / self.fps)
                cols[f"videos/{key}/to_timestamp"].append((ep.from_frame[key] + ep.length) / self.fps)
            cols["meta/episodes/chunk_index"].append(0)
            cols["meta/episodes/file_index"].append(0)
            for feat, st in ep.stats.items():
                for name, v in st.items():
                    stat_cols.setdefault(f"stats/{feat}/{name}", []).append(np.asarray(v).reshape(-1).tolist())
        table = pa.table({**cols, **stat_cols})
        path = self.tmp / L.EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(table, path)

    def _stats(self) -> dict[str, dict[str, np.ndarray]]:
        stats = {}
        for k, parts in self._cols.items():
            v = np.concatenate(parts)
            stats[k] = feature_stats(v if v.ndim == 2 else v[:, None])
        for key, samples in self._img_samples.items():
            stats[key] = image_stats(np.concatenate(samples))
        return stats

    def finalize(self) -> Path:
        """Flush the videos, write metadata, and move the dataset onto `root` atomically."""
        if self._done:
            return self.root
        if not self._episodes:
            self.abort()
            raise ValueError("no episodes were added; nothing to write")
        for vs in self._videos.values():
            for packet in vs.stream.encode():
                vs.container.mux(packet)
            vs.container.close()
        feats = self._features()
        (self.tmp / "meta").mkdir(exist_ok=True)
        self._write_data(feats)
        self._write_tasks()
        self._write_episodes()
        (self.tmp / L.STATS_PATH).write_text(json.dumps(_jsonable(self._stats()), indent=2))
        info = {
            "codebase_version": L.CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self._episodes),
            "total_frames": self._n_frames,
            "total_tasks": len(self._tasks),
            "chunks_size": L.DEFAULT_CHUNKS_SIZE,
            "data_files_size_in_mb": L.DEFAULT_DATA_FILES_SIZE_MB,
            "video_files_size_in_mb": L.DEFAULT_VIDEO_FILES_SIZE_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self._episodes)}"},
            "data_path": L.DATA_PATH,
            "video_path": L.VIDEO_PATH if self.cameras else None,
            "features": feats,
        }
        # info.json last inside the temp dir, then one rename: the target is complete or absent.
        (self.tmp / L.INFO_PATH).write_text(json.dumps(info, indent=4))
        self._swap_into_place()
        self._done = True
        return self.root

    def _swap_into_place(self) -> None:
        old = None
        if self.root.exists():
            if any(self.root.iterdir()):
                if not self.overwrite:
                    raise FileExistsError(f"{self.root} appeared while writing; pass overwrite=true to replace it")
                old = self.root.parent / f".{self.root.name}.old-{uuid.uuid4().hex[:8]}"
                self.root.rename(old)
            else:
                self.root.rmdir()
        self.tmp.rename(self.root)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)

    def abort(self) -> None:
        for vs in self._videos.values():
            try:
                vs.container.close()
            except Exception:
                pass
        self._videos.clear()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._done = True

    def __enter__(self) -> "LeRobotWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
        elif not self._done:
            self.finalize()
