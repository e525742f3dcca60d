"""Read LeRobotDataset v3.0 and v2.1 with pyarrow + PyAV (no `lerobot` dependency).

Vectors (state, action, indices, timestamps) are loaded eagerly into memory and
validated at construction (cheap: metadata, parquet columns, video stream headers), so a
malformed dataset fails before training with an error naming the file and the field.
Video frames are decoded lazily by timestamp (`from_timestamp + timestamp`, LeRobot's
rule) with decoders opened per process on first use, so the source can be built in the
main process and forked into DataLoader workers.

Decoding strategy: when every decoded frame of the dataset fits `video_cache_mb`, a whole
episode of a camera is decoded on first touch and kept (small datasets: each frame is
decoded once per worker); otherwise each frame is decoded by a seek (g=2 keeps that cheap).
"""

from __future__ import annotations

import gc
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from anchoralign.data.episodes import DatasetFormatError, map_gripper
from anchoralign.data.lerobot import layout as L
from anchoralign.data.schema import ACTION_DIM, PROPRIO_DIM, CAMERAS


def read_parquet(path: Path, columns: Sequence[str] | None = None, optional: Sequence[str] = ()) -> pa.Table:
    """pyarrow read whose errors name the file and the columns (truncated files, missing columns)."""
    if not path.is_file():
        raise DatasetFormatError(path, ",".join(columns or ["<file>"]), "file not found")
    try:
        schema = pq.read_schema(path)
    except (pa.ArrowException, OSError) as e:
        raise DatasetFormatError(
            path, ",".join(columns or ["<file>"]), f"unreadable parquet file ({e})",
            "the file is truncated or corrupt: re-download or re-collect the dataset") from e
    if columns is not None:
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise DatasetFormatError(path, missing[0], f"column missing (file has {schema.names})")
        columns = list(columns) + [c for c in optional if c in schema.names]
    try:
        return pq.read_table(path, columns=columns)
    except (pa.ArrowException, OSError) as e:
        raise DatasetFormatError(path, ",".join(columns or ["<file>"]), f"unreadable parquet data ({e})",
                                 "the file is truncated or corrupt: re-download or re-collect the dataset") from e


def _vectors(col: pa.ChunkedArray, dim: int, path: Path, name: str) -> np.ndarray:
    arr = col.combine_chunks()
    n = len(arr)
    if pa.types.is_list(arr.type) or pa.types.is_fixed_size_list(arr.type) or pa.types.is_large_list(arr.type):
        flat = arr.flatten().to_numpy(zero_copy_only=False)
        if flat.size != n * dim:
            raise DatasetFormatError(path, name, f"rows are not all of length {dim} ({flat.size} values for {n} rows)")
        return flat.reshape(n, dim).astype(np.float32, copy=False)
    if dim == 1:
        return arr.to_numpy(zero_copy_only=False).reshape(n, 1).astype(np.float32, copy=False)
    raise DatasetFormatError(path, name, f"expected a list column of length {dim}, got {arr.type}")


# Decoder handles inherited from a parent process (see LeRobotSource._ensure_process).
_INHERITED_HANDLES: list[dict] = []

# A forked DataLoader worker must never free a PyAV object it inherited: freeing a decoder or a
# reformatter joins FFmpeg threads that exist only in the parent, and the worker hangs for good.
# Dropping references is handled above; the cyclic GC is the other way in. A parent's unreachable
# cycle that holds a container (garbage not yet collected when the worker forks) is collected in
# the child on its first GC pass, whatever that pass was triggered by: the hang then depends on
# the allocation history of the whole parent process (the full test suite hung in an augmentation
# op this way, never the test alone). Freezing everything the child inherited moves it out of the
# collector's reach; the child's own objects are collected as usual, and the parent's garbage is
# the parent's to free (CPython's documented pattern for fork without exec, gc.freeze).
os.register_at_fork(after_in_child=gc.freeze)


@dataclass
class _VideoRef:
    path: Path
    from_timestamp: float


class LeRobotSource:
    """A LeRobot v3.0 / v2.1 dataset as an `EpisodeSource`.

    Args:
        root: dataset root (holds ``meta/info.json``).
        cameras: project camera name -> LeRobot video key, ordered (``front`` first).
            ``None`` uses ``observation.images.front`` / ``observation.images.wrist``.
        state_key, action_key: LeRobot feature names of proprio and action.
        action_indices: 7 indices into the dataset's action vector (in our order), required
            when its action is not 7-D; likewise ``state_indices`` (8) for the state.
        gripper_convention: the dataset's gripper encoding (see `episodes.map_gripper`);
            mapped to ours (1 = closed) on the action's last dim.
        tolerance_s: how far a decoded frame may be from its timestamp (LeRobot: 1e-4 s).
        video_cache_mb: per-process budget for decoded frames (see module docstring).
        validate_videos: open every video's header at construction to check its length.
    """

    def __init__(
        self,
        root: str | Path,
        cameras: dict[str, str] | None = None,
        state_key: str = L.STATE_KEY,
        action_key: str = L.ACTION_KEY,
        action_indices: Sequence[int] | None = None,
        state_indices: Sequence[int] | None = None,
        gripper_convention: str = "1_0",
        tolerance_s: float = 1e-4,
        video_cache_mb: float = 512,
        validate_videos: bool = True,
    ):
        self.root = Path(root).expanduser().resolve()
        self.info = L.read_info(self.root)
        self.info_path = self.root / L.INFO_PATH
        self.version: str = self.info["codebase_version"]
        self._fps = float(self.info["fps"])
        self.cameras = dict(cameras) if cameras is not None else dict(L.DEFAULT_CAMERA_KEYS)
        unknown = [c for c in self.cameras if c not in CAMERAS]
        if unknown or list(self.cameras) != list(CAMERAS[: len(self.cameras)]):
            raise ValueError(f"cameras must map {CAMERAS} (in that order, wrist optional) to dataset keys; "
                             f"got {list(self.cameras)}")
        self.state_key, self.action_key = state_key, action_key
        self.gripper_convention = gripper_convention
        map_gripper(np.zeros(1, np.float32), gripper_convention)  # validates the name early
        self.tolerance_s = float(tolerance_s)
        self._check_features(action_indices, state_indices)

        self._load_episodes_and_data()
        self._check_values()
        self._video_refs = self._resolve_videos()
        frame_bytes = sum(int(np.prod(self.info["features"][k]["shape"])) for k in self._video_cams.values())
        self.cache_whole_episodes = frame_bytes * self.total_frames <= video_cache_mb * 2**20
        self.video_cache_mb = float(video_cache_mb)
        if validate_videos:
            self._check_videos()
        self._reset_process_state()

    # ------------------------------------------------------------------ protocol
    @property
    def source_path(self) -> Path:
        return self.root

    @property
    def num_episodes(self) -> int:
        return len(self._lengths)

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.cameras)

    @property
    def total_frames(self) -> int:
        return int(self._lengths.sum())

    def episode_length(self, ep: int) -> int:
        return int(self._lengths[ep])

    def instruction(self, ep: int) -> str:
        return self._instructions[ep]

    def actions(self, ep: int) -> np.ndarray:
        s, e = self._bounds(ep)
        return self._actions[s:e]

    def states(self, ep: int) -> np.ndarray:
        s, e = self._bounds(ep)
        return self._states[s:e]

    def timestamps(self, ep: int) -> np.ndarray:
        s, e = self._bounds(ep)
        return self._timestamps[s:e]

    def frame_images(self, ep: int, t: int) -> dict[str, np.ndarray]:
        self._ensure_process()
        return {cam: self._image_frame(cam, ep, t) if cam in self._image_cams else self._frame(cam, ep, t)
                for cam in self.cameras}

    def stats_json(self) -> dict[str, Any] | None:
        """`meta/stats.json` as a dict (None when absent, e.g. many v2.1 sets)."""
        p = self.root / L.STATS_PATH
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except json.JSONDecodeError as e:
            raise DatasetFormatError(p, "meta/stats.json", f"not valid JSON ({e})") from e

    @property
    def action_indices(self) -> list[int]:
        return self._action_idx

    @property
    def state_indices(self) -> list[int]:
        return self._state_idx

    # ------------------------------------------------------------------ metadata
    def _check_features(self, action_indices, state_indices) -> None:
        feats = self.info["features"]
        p = self.info_path
        for cam, key in self.cameras.items():
            if key not in feats:
                raise DatasetFormatError(
                    p, key, f"camera '{cam}' is mapped to a feature the dataset lacks "
                    f"(its video/image features: {[k for k, v in feats.items() if v.get('dtype') in ('video', 'image')]})",
                    "set data.source.cameras.<camera> to one of them (LIBERO's names: data=lerobot_libero)")
            if feats[key].get("dtype") not in ("video", "image"):
                raise DatasetFormatError(p, key, f"dtype {feats[key].get('dtype')!r} is not a camera (video or image)",
                                         "map data.source.cameras.<camera> to a video or image feature")
        # `image` features are PNG/JPEG bytes inside the data parquet (e.g. HuggingFaceVLA/libero).
        self._image_cams = {c: k for c, k in self.cameras.items() if feats[k]["dtype"] == "image"}
        self._video_cams = {c: k for c, k in self.cameras.items() if feats[k]["dtype"] == "video"}
        for key, what in ((self.state_key, "data.source.state_key"), (self.action_key, "data.source.action_key")):
            if key not in feats:
                raise DatasetFormatError(p, key, f"feature not in dataset (features: {sorted(feats)})",
                                         f"set {what} to one of them")
        self._action_dim = int(feats[self.action_key]["shape"][0])
        self._state_dim = int(feats[self.state_key]["shape"][0])
        self._action_idx = self._index_map(self.action_key, self._action_dim, ACTION_DIM, action_indices,
                                           "data.source.action_indices")
        self._state_idx = self._index_map(self.state_key, self._state_dim, PROPRIO_DIM, state_indices,
                                          "data.source.state_indices")

    def _index_map(self, key: str, have: int, want: int, indices, option: str) -> list[int]:
        if indices is None:
            if have != want:
                raise DatasetFormatError(
                    self.info_path, key, f"dimension is {have}, the project expects {want}",
                    f"give an explicit mapping {option}=[i_0,...,i_{want - 1}] (indices into the dataset's {key})")
            return list(range(want))
        indices = [int(i) for i in indices]
        if len(indices) != want or not all(0 <= i < have for i in indices):
            raise DatasetFormatError(self.info_path, key,
                                     f"{option}={indices} must be {want} indices in [0, {have})")
        return indices

    def _load_episodes_and_data(self) -> None:
        if self.version == "v3.0":
            self._load_v3()
        else:
            self._load_v21()

    def _load_v3(self) -> None:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise DatasetFormatError(self.root / "meta/episodes", "meta/episodes", "no episode parquet files found")
        want = ["episode_index", "length", "data/chunk_index", "data/file_index"]
        for key in self.cameras.values():
            want += [f"videos/{key}/{c}" for c in ("chunk_index", "file_index", "from_timestamp", "to_timestamp")]
        tables = [read_parquet(f, want, optional=["tasks"]) for f in files]
        meta = pa.concat_tables(tables, promote_options="default").to_pydict()
        order = np.argsort(meta["episode_index"], kind="stable")
        self._ep_meta = [{k: meta[k][i] for k in meta} for i in order]
        self._episodes_file = files[0]
        data_files = sorted({(m["data/chunk_index"], m["data/file_index"]) for m in self._ep_meta})
        paths = [self.root / self.info.get("data_path", L.DATA_PATH).format(chunk_index=c, file_index=f)
                 for c, f in data_files]
        self._load_rows(paths)
        tasks_path = self.root / L.TASKS_PATH
        tt = read_parquet(tasks_path)
        names = tt.column_names
        text_col = "task" if "task" in names else ("__index_level_0__" if "__index_level_0__" in names else None)
        if text_col is None or "task_index" not in names:
            raise DatasetFormatError(tasks_path, "task", f"expected columns task, task_index; got {names}")
        self._tasks = dict(zip(tt.column("task_index").to_pylist(), tt.column(text_col).to_pylist()))
        self._finish_episodes(tasks_path)

    def _load_v21(self) -> None:
        ep_path = self.root / L.V21_EPISODES_PATH
        if not ep_path.is_file():
            raise DatasetFormatError(ep_path, "meta/episodes.jsonl", "file not found (required by v2.1)")
        self._ep_meta = sorted((json.loads(line) for line in ep_path.read_text().splitlines() if line.strip()),
                               key=lambda m: m["episode_index"])
        self._episodes_file = ep_path
        chunks = int(self.info.get("chunks_size", L.DEFAULT_CHUNKS_SIZE))
        tmpl = self.info.get("data_path", "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet")
        paths = [self.root / tmpl.format(episode_chunk=m["episode_index"] // chunks, episode_index=m["episode_index"])
                 for m in self._ep_meta]
        self._load_rows(paths)
        tasks_path = self.root / L.V21_TASKS_PATH
        if not tasks_path.is_file():
            raise DatasetFormatError(tasks_path, "meta/tasks.jsonl", "file not found (required by v2.1)")
        rows = [json.loads(line) for line in tasks_path.read_text().splitlines() if line.strip()]
        self._tasks = {r["task_index"]: r["task"] for r in rows}
        self._finish_episodes(tasks_path)

    def _load_rows(self, paths: list[Path]) -> None:
        cols = ["episode_index", "frame_index", "timestamp", "task_index", self.state_key, self.action_key]
        ep, fr, ts, task, st, ac, src, local = [], [], [], [], [], [], [], []
        for i, p in enumerate(paths):
            t = read_parquet(p, cols)
            ep.append(t.column("episode_index").to_numpy())
            fr.append(t.column("frame_index").to_numpy())
            ts.append(t.column("timestamp").to_numpy().astype(np.float64))
            task.append(t.column("task_index").to_numpy())
            st.append(_vectors(t.column(self.state_key), self._state_dim, p, self.state_key))
            ac.append(_vectors(t.column(self.action_key), self._action_dim, p, self.action_key))
            src.append(np.full(len(t), i, dtype=np.int32))
            local.append(np.arange(len(t), dtype=np.int64))
        ep_a, fr_a = np.concatenate(ep), np.concatenate(fr)
        order = np.lexsort((fr_a, ep_a))
        self._data_paths = paths
        self._row_episode = ep_a[order]
        self._row_frame = fr_a[order]
        self._timestamps = np.concatenate(ts)[order]
        self._row_task = np.concatenate(task)[order]
        self._raw_states = np.concatenate(st)[order]
        self._raw_actions = np.concatenate(ac)[order]
        self._row_file = np.concatenate(src)[order]
        self._row_local = np.concatenate(local)[order]  # row within its data file (image features)

    def _finish_episodes(self, tasks_path: Path) -> None:
        ep_ids = np.array([m["episode_index"] for m in self._ep_meta], dtype=np.int64)
        self._lengths = np.array([m["length"] for m in self._ep_meta], dtype=np.int64)
        starts = np.searchsorted(self._row_episode, ep_ids, side="left")
        ends = np.searchsorted(self._row_episode, ep_ids, side="right")
        for i, (s, e) in enumerate(zip(starts, ends)):
            path = self._data_paths[self._row_file[s]] if e > s else self._data_paths[0]
            if e - s != self._lengths[i]:
                raise DatasetFormatError(path, "episode_index",
                                         f"episode {ep_ids[i]} has {e - s} rows, {self._episodes_file.name} says "
                                         f"length {self._lengths[i]}", "the data file is incomplete")
            if not np.array_equal(self._row_frame[s:e], np.arange(e - s)):
                raise DatasetFormatError(path, "frame_index", f"episode {ep_ids[i]} frames are not 0..{e - s - 1}")
        self._starts, self._ends = starts, ends
        self._episode_ids = ep_ids
        self._instructions = []
        for i, s in enumerate(starts):
            ti = int(self._row_task[s])
            if ti in self._tasks:
                self._instructions.append(str(self._tasks[ti]))
            elif self._ep_meta[i].get("tasks"):
                self._instructions.append(str(self._ep_meta[i]["tasks"][0]))
            else:
                raise DatasetFormatError(tasks_path, "task_index", f"task_index {ti} of episode {ep_ids[i]} not found")

    def _bounds(self, ep: int) -> tuple[int, int]:
        return int(self._starts[ep]), int(self._ends[ep])

    def _check_values(self) -> None:
        """Map into project conventions, then reject NaN/inf naming file, field, episode and frame."""
        for raw, key in ((self._raw_actions, self.action_key), (self._raw_states, self.state_key)):
            bad = ~np.isfinite(raw)
            if bad.any():
                r, d = np.argwhere(bad)[0]
                raise DatasetFormatError(
                    self._data_paths[self._row_file[r]], key,
                    f"non-finite value (NaN/inf) in episode {self._row_episode[r]}, frame {self._row_frame[r]}, "
                    f"dim {d}", "clean or drop that episode before training")
        self._actions = np.ascontiguousarray(self._raw_actions[:, self._action_idx])
        self._actions[:, -1] = map_gripper(self._actions[:, -1], self.gripper_convention)
        self._states = np.ascontiguousarray(self._raw_states[:, self._state_idx])
        del self._raw_actions, self._raw_states

    # ------------------------------------------------------------------ videos
    def _resolve_videos(self) -> dict[str, list[_VideoRef]]:
        refs: dict[str, list[_VideoRef]] = {}
        chunks = int(self.info.get("chunks_size", L.DEFAULT_CHUNKS_SIZE))
        tmpl = self.info.get("video_path")
        if not self._video_cams:
            return refs
        if not tmpl:
            raise DatasetFormatError(self.info_path, "video_path", "null but the config asks for video cameras")
        for cam, key in self._video_cams.items():
            out = []
            for m in self._ep_meta:
                if self.version == "v3.0":
                    p = self.root / tmpl.format(video_key=key, chunk_index=m[f"videos/{key}/chunk_index"],
                                                file_index=m[f"videos/{key}/file_index"])
                    out.append(_VideoRef(p, float(m[f"videos/{key}/from_timestamp"])))
                else:
                    e = m["episode_index"]
                    p = self.root / tmpl.format(video_key=key, episode_chunk=e // chunks, episode_index=e)
                    out.append(_VideoRef(p, 0.0))
            refs[cam] = out
        return refs

    def _check_videos(self) -> None:
        import av

        probed: dict[Path, tuple[int, float]] = {}
        for cam, refs in self._video_refs.items():
            key = self.cameras[cam]
            for ep, ref in enumerate(refs):
                if ref.path not in probed:
                    if not ref.path.is_file():
                        raise DatasetFormatError(ref.path, key, "video file not found")
                    try:
                        with av.open(str(ref.path)) as c:
                            s = c.streams.video[0]
                            n = int(s.frames)
                            if n <= 0 and s.duration is not None:
                                n = int(round(float(s.duration * s.time_base) * self._fps))
                            rate = float(s.average_rate) if s.average_rate else self._fps
                            probed[ref.path] = (n, rate)
                    except (av.error.FFmpegError, IndexError) as e:
                        raise DatasetFormatError(ref.path, key, f"cannot open video stream ({e})") from e
                n, _ = probed[ref.path]
                s, e = self._bounds(ep)
                need = ref.from_timestamp + float(self._timestamps[e - 1])
                if need > (n - 1) / self._fps + self.tolerance_s:
                    raise DatasetFormatError(
                        ref.path, f"videos/{key}/to_timestamp",
                        f"episode {self._episode_ids[ep]} needs a frame at {need:.4f}s but the video holds {n} frames "
                        f"(last at {(n - 1) / self._fps:.4f}s): the video is shorter than its timestamps",
                        "re-encode the video or re-collect the dataset")

    def _reset_process_state(self) -> None:
        self._pid = os.getpid()
        self._containers: dict[Path, Any] = {}
        self._cache: OrderedDict[tuple, Any] = OrderedDict()
        self._cache_bytes = 0
        self._parquet_files: dict[int, pq.ParquetFile] = {}
        self._row_group_starts: dict[int, np.ndarray] = {}

    def _ensure_process(self) -> None:
        if self._pid != os.getpid():  # forked into a worker: never share decoder state across processes
            # Closing a decoder inherited through fork joins codec threads that do not exist in this
            # process and hangs; keep the parent's handles alive and untouched instead.
            _INHERITED_HANDLES.append(self._containers)
            self._reset_process_state()

    def __getstate__(self) -> dict[str, Any]:
        d = self.__dict__.copy()
        d["_containers"], d["_cache"], d["_cache_bytes"], d["_pid"] = {}, OrderedDict(), 0, -1
        d["_parquet_files"], d["_row_group_starts"] = {}, {}
        return d

    def close(self) -> None:
        for c in self._containers.values():
            c.close()
        self._reset_process_state()

    def _container(self, path: Path):
        import av

        c = self._containers.get(path)
        if c is None:
            c = av.open(str(path))
            c.streams.video[0].thread_type = "SLICE"
            c.streams.video[0].codec_context.thread_count = 1  # tiny frames; workers give the parallelism
            self._containers[path] = c
        return c

    def _decode(self, cam: str, ep: int, targets: np.ndarray) -> np.ndarray:
        """Frames of camera `cam` at absolute times `targets` (seconds, sorted) of the episode's mp4."""
        ref = self._video_refs[cam][ep]
        c = self._container(ref.path)
        stream = c.streams.video[0]
        tb = float(stream.time_base)
        tol = self.tolerance_s
        c.seek(max(0, int((targets[0] - tol) / tb)), stream=stream, backward=True, any_frame=False)
        out: list[np.ndarray | None] = [None] * len(targets)
        i, n = 0, len(targets)
        for frame in c.decode(stream):
            if frame.pts is None:
                continue
            t = frame.pts * tb
            if t < targets[i] - tol:  # the seek lands on an earlier keyframe
                continue
            if t > targets[i] + tol:  # past the target: that frame is missing
                break
            img = frame.to_ndarray(format="rgb24", threads=1)  # sws threads hang after fork
            while i < n and abs(t - targets[i]) <= tol:
                out[i] = img
                i += 1
            if i == n:
                break
        if i < len(targets):
            raise DatasetFormatError(
                ref.path, f"videos/{self.cameras[cam]}/from_timestamp",
                f"no frame within {tol}s of t={targets[i]:.4f}s (episode {self._episode_ids[ep]}, "
                f"frame {int(round((targets[i] - ref.from_timestamp) * self._fps))}): the video is shorter than its "
                "timestamps or its frame times do not match", "re-encode the video or re-collect the dataset")
        return np.stack(out)

    def _frame(self, cam: str, ep: int, t: int) -> np.ndarray:
        ref = self._video_refs[cam][ep]
        ts = self.timestamps(ep)
        if not self.cache_whole_episodes:
            return self._decode(cam, ep, np.array([ref.from_timestamp + ts[t]]))[0]
        key = (cam, ep)
        frames = self._cache.get(key)
        if frames is None:
            frames = self._decode(cam, ep, ref.from_timestamp + ts)
            self._cache_put(key, frames)
        else:
            self._cache.move_to_end(key)
        return frames[t]

    def _cache_put(self, key: tuple, value: np.ndarray | list) -> None:
        """LRU insert bounded by `video_cache_mb` (decoded frames or a row group's encoded images)."""
        def size(v) -> int:
            if isinstance(v, np.ndarray):
                return v.nbytes
            return sum(len(x["bytes"] or b"") if isinstance(x, dict) else len(x or b"") for x in v)

        self._cache[key] = value
        self._cache_bytes += size(value)
        while self._cache_bytes > self.video_cache_mb * 2**20 and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self._cache_bytes -= size(old)

    def _image_frame(self, cam: str, ep: int, t: int) -> np.ndarray:
        """Decode an `image` feature (encoded bytes in the data parquet) for step t."""
        import io

        from PIL import Image

        key = self._image_cams[cam]
        r = self._bounds(ep)[0] + t
        fi, local = int(self._row_file[r]), int(self._row_local[r])
        path = self._data_paths[fi]
        pf = self._parquet_files.get(fi)
        if pf is None:
            pf = self._parquet_files[fi] = pq.ParquetFile(path)
            self._row_group_starts[fi] = np.cumsum([0] + [pf.metadata.row_group(g).num_rows
                                                          for g in range(pf.num_row_groups)])
        g = int(np.searchsorted(self._row_group_starts[fi], local, side="right") - 1)
        ck = (key, fi, g)
        col = self._cache.get(ck)
        if col is None:
            try:
                col = pf.read_row_group(g, columns=[key]).column(key).to_pylist()
            except (pa.ArrowException, OSError) as e:
                raise DatasetFormatError(path, key, f"unreadable image column ({e})") from e
            self._cache_put(ck, col)
        else:
            self._cache.move_to_end(ck)
        v = col[local - int(self._row_group_starts[fi][g])]
        raw = v["bytes"] if isinstance(v, dict) else v
        if raw is None:
            raise DatasetFormatError(path, key, f"episode {self._episode_ids[ep]} frame {t} has no image bytes")
        return np.asarray(Image.open(io.BytesIO(raw)).convert("RGB"))

    def episode_frames(self, cam: str, ep: int) -> np.ndarray:
        """All frames of one camera for one episode, uint8 [T, H, W, 3] (for checks and converters)."""
        self._ensure_process()
        if cam in self._image_cams:
            return np.stack([self._image_frame(cam, ep, t) for t in range(self.episode_length(ep))])
        ref = self._video_refs[cam][ep]
        return self._decode(cam, ep, ref.from_timestamp + self.timestamps(ep))
