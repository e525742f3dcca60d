"""LeRobotDataset on-disk layout shared by the writer and the reader.

Facts from LeRobot 0.6 (docs/design.md §11): v3.0 concatenates many episodes
per parquet / mp4 file (`chunk-XXX/file-YYY`), v2.1 stores one parquet and one mp4 per
episode with JSON-lines metadata. Only names and schema live here; no I/O policy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from anchoralign.data.episodes import DatasetFormatError

CODEBASE_VERSION = "v3.0"
SUPPORTED_VERSIONS = ("v3.0", "v2.1")

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"

# v2.1 (one file per episode, JSON lines metadata)
V21_EPISODES_PATH = "meta/episodes.jsonl"
V21_TASKS_PATH = "meta/tasks.jsonl"
V21_EPISODES_STATS_PATH = "meta/episodes_stats.jsonl"

DEFAULT_CHUNKS_SIZE = 1000
DEFAULT_DATA_FILES_SIZE_MB = 100
DEFAULT_VIDEO_FILES_SIZE_MB = 200

# Our dataset's feature keys (docs/design.md §4).
IMAGE_PREFIX = "observation.images."
STATE_KEY = "observation.state"
ACTION_KEY = "action"
DEFAULT_CAMERA_KEYS = {"front": IMAGE_PREFIX + "front", "wrist": IMAGE_PREFIX + "wrist"}

# Bookkeeping columns every LeRobot data parquet has (LeRobot's DEFAULT_FEATURES).
INDEX_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

STAT_NAMES = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "finger_l", "finger_r"]


def video_feature(height: int, width: int, fps: int, codec: str, encoder_opts: dict[str, Any]) -> dict[str, Any]:
    """The `features` entry of a video stream, as LeRobot writes it after probing."""
    info = {
        "video.height": height,
        "video.width": width,
        "video.codec": codec,
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": False,
        "video.fps": fps,
        "video.channels": 3,
        "has_audio": False,
    }
    info.update({f"video.{k}": v for k, v in encoder_opts.items()})
    return {"dtype": "video", "shape": [height, width, 3], "names": ["height", "width", "channels"], "info": info}


def vector_feature(dim: int, names: list[str] | None, fps: int) -> dict[str, Any]:
    return {"dtype": "float32", "shape": [dim], "names": names, "fps": fps}


def arrow_type(feature: dict[str, Any]) -> pa.DataType:
    """Arrow type of a non-video feature as HF `datasets` stores it (shape (1,) = scalar)."""
    dt = pa.from_numpy_dtype(np.dtype(feature["dtype"]))
    shape = list(feature["shape"])
    if shape == [1]:
        return dt
    if len(shape) == 1:
        return pa.list_(dt, shape[0])
    raise NotImplementedError(f"feature shape {shape}: only scalars and vectors are written")


def read_info(root: Path) -> dict[str, Any]:
    """Load and sanity-check `meta/info.json`; errors name the file and the field."""
    path = root / INFO_PATH
    if not path.is_file():
        raise DatasetFormatError(
            path, "meta/info.json", "file not found: this is not a LeRobot dataset root",
            f"point data.root at a directory containing meta/info.json (got {root})")
    try:
        info = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatasetFormatError(path, "meta/info.json", f"not valid JSON ({e})") from e
    version = info.get("codebase_version")
    if version not in SUPPORTED_VERSIONS:
        raise DatasetFormatError(
            path, "codebase_version", f"unsupported version {version!r}",
            f"supported: {', '.join(SUPPORTED_VERSIONS)}; convert the dataset with LeRobot's converter")
    for key in ("fps", "features", "total_episodes"):
        if key not in info:
            raise DatasetFormatError(path, key, "missing from info.json")
    return info
