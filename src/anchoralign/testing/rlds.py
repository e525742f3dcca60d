"""A tiny LIBERO-like RLDS builder dir written the way TFDS writes one, for tests and demos.

Same keys, dtypes, encodings and file layout as OpenVLA's ``libero_*_no_noops`` sets
(``<root>/<name>/<version>/{dataset_info.json, features.json, <builder>-train.tfrecord-XXXXX-of-YYYYY}``),
just with few, short episodes and small JPEG frames. The raw values are returned so tests can check
that the reader gives them back.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image

from anchoralign.data.rlds.example import encode_example
from anchoralign.data.rlds.tfrecord import TFRecordWriter

_CLS = "tensorflow_datasets.core.features."


def _tensor(shape: Sequence[int], dtype: str, desc: str, scalar: bool = False) -> dict:
    return {
        "pythonClassName": _CLS + ("scalar.Scalar" if scalar else "tensor_feature.Tensor"),
        "tensor": {"shape": {"dimensions": [str(d) for d in shape]} if shape else {}, "dtype": dtype,
                   "encoding": "none"},
        "description": desc,
    }


def _image(size: int, desc: str) -> dict:
    return {
        "pythonClassName": _CLS + "image_feature.Image",
        "image": {"shape": {"dimensions": [str(size), str(size), "3"]}, "dtype": "uint8", "encodingFormat": "jpeg"},
        "description": desc,
    }


def _text(desc: str) -> dict:
    return {"pythonClassName": _CLS + "text_feature.Text", "text": {}, "description": desc}


def _dict(features: dict) -> dict:
    return {"pythonClassName": _CLS + "features_dict.FeaturesDict", "featuresDict": {"features": features}}


def libero_features_json(image_size: int = 256) -> dict:
    """The features tree of OpenVLA's modified LIBERO RLDS sets (at any square image size)."""
    step = _dict({
        "observation": _dict({
            "image": _image(image_size, "Main camera RGB observation."),
            "wrist_image": _image(image_size, "Wrist camera RGB observation."),
            "state": _tensor([8], "float32", "Robot EEF state (6D pose, 2D gripper)."),
            "joint_state": _tensor([7], "float32", "Robot joint angles."),
        }),
        "action": _tensor([7], "float32", "Robot EEF action."),
        "discount": _tensor([], "float32", "Discount if provided, default to 1.", scalar=True),
        "reward": _tensor([], "float32", "Reward if provided, 1 on final step for demos.", scalar=True),
        "is_first": _tensor([], "bool", "True on first step of the episode.", scalar=True),
        "is_last": _tensor([], "bool", "True on last step of the episode.", scalar=True),
        "is_terminal": _tensor([], "bool", "True on last step of the episode if it is a terminal step.",
                               scalar=True),
        "language_instruction": _text("Language Instruction."),
    })
    return _dict({
        "steps": {"pythonClassName": _CLS + "dataset_feature.Dataset",
                  "sequence": {"feature": step, "length": "-1"}},
        "episode_metadata": _dict({"file_path": _text("Path to the original data file.")}),
    })


@dataclass
class FixtureEpisode:
    actions: np.ndarray  # [T, 7] float32, raw LIBERO (gripper -1 open / +1 close)
    states: np.ndarray  # [T, 8] float32
    joint_states: np.ndarray  # [T, 7] float32
    image_jpegs: list[bytes]  # T encoded agentview frames, as stored
    wrist_jpegs: list[bytes]
    images: np.ndarray  # [T, H, W, 3] uint8 before JPEG
    wrist_images: np.ndarray
    instruction: str  # as stored (mixed case, to exercise lower-casing)
    file_path: str


@dataclass
class LiberoFixture:
    builder_dir: Path  # <root>/<name>/<version>
    episodes: list[FixtureEpisode]
    shard_paths: list[Path]


def _frame(rng: np.random.Generator, size: int, t: int, hue: int) -> np.ndarray:
    """A smooth frame (JPEG keeps it close) with a square that moves with t."""
    y, x = np.mgrid[0:size, 0:size]
    img = np.stack([(x * 255 // max(size - 1, 1)), (y * 255 // max(size - 1, 1)),
                    np.full_like(x, (hue * 40) % 256)], axis=-1).astype(np.uint8)
    s = max(size // 4, 1)
    o = (t * 2) % max(size - s, 1)
    img[o:o + s, o:o + s] = rng.integers(0, 256, 3, dtype=np.uint8)
    return img


def _jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def make_episode(rng: np.random.Generator, length: int, image_size: int, index: int) -> FixtureEpisode:
    actions = rng.uniform(-1, 1, (length, 7)).astype(np.float32)
    # LIBERO gripper actions are exactly -1 (open) or +1 (close): open, then close part-way through.
    actions[:, 6] = np.where(np.arange(length) >= length // 2, 1.0, -1.0)
    states = rng.normal(0, 0.3, (length, 8)).astype(np.float32)
    states[:, 6:] = np.abs(states[:, 6:]) * 0.1 * np.array([1, -1], np.float32)  # finger qpos ±
    joints = rng.normal(0, 1, (length, 7)).astype(np.float32)
    images = np.stack([_frame(rng, image_size, t, index) for t in range(length)])
    wrist = np.stack([_frame(rng, image_size, t + 3, index + 1)[::-1] for t in range(length)])
    verbs = ["Pick up the Black Bowl and place it on the plate", "Put the RED mug on the left plate",
             "open the top drawer of the cabinet"]
    return FixtureEpisode(
        actions=actions, states=states, joint_states=joints,
        image_jpegs=[_jpeg(f) for f in images], wrist_jpegs=[_jpeg(f) for f in wrist],
        images=images, wrist_images=np.ascontiguousarray(wrist),
        instruction=verbs[index % len(verbs)],
        file_path=f"/data/libero/demo_{index}.hdf5",
    )


def encode_libero_episode(ep: FixtureEpisode) -> bytes:
    """One episode as TFDS serialises it: one Example, step values stacked under flattened keys."""
    T = len(ep.actions)
    is_last = np.zeros(T, bool)
    is_last[-1] = True
    reward = is_last.astype(np.float32)
    return encode_example({
        "steps/observation/image": ep.image_jpegs,
        "steps/observation/wrist_image": ep.wrist_jpegs,
        "steps/observation/state": ep.states,
        "steps/observation/joint_state": ep.joint_states,
        "steps/action": ep.actions,
        "steps/discount": np.ones(T, np.float32),
        "steps/reward": reward,
        "steps/is_first": np.arange(T) == 0,
        "steps/is_last": is_last,
        "steps/is_terminal": is_last,
        "steps/language_instruction": [ep.instruction] * T,
        "episode_metadata/file_path": [ep.file_path],
    })


def write_libero_rlds(
    root: str | Path,
    name: str = "libero_spatial_no_noops",
    builder_name: str = "libero_spatial",
    version: str = "1.0.0",
    episode_lengths: Sequence[int] = (6, 9, 5),
    shard_sizes: Sequence[int] = (2, 1),
    image_size: int = 32,
    seed: int = 0,
) -> LiberoFixture:
    """Write ``<root>/<name>/<version>/`` with ``sum(shard_sizes) == len(episode_lengths)`` episodes.

    ``builder_name`` is the shard stem recorded in dataset_info.json (LIBERO-10's is ``liber_o10``).
    """
    if sum(shard_sizes) != len(episode_lengths):
        raise ValueError(f"shard_sizes {tuple(shard_sizes)} must sum to the episode count {len(episode_lengths)}")
    rng = np.random.default_rng(seed)
    out = Path(root) / name / version
    out.mkdir(parents=True, exist_ok=True)
    episodes = [make_episode(rng, T, image_size, i) for i, T in enumerate(episode_lengths)]
    n = len(shard_sizes)
    paths, e, total = [], 0, 0
    for s, count in enumerate(shard_sizes):
        p = out / f"{builder_name}-train.tfrecord-{s:05d}-of-{n:05d}"
        with TFRecordWriter(p) as w:
            for ep in episodes[e:e + count]:
                w.write(encode_libero_episode(ep))
        e += count
        total += p.stat().st_size
        paths.append(p)
    info = {
        "citation": "",
        "description": "Tiny LIBERO-like fixture written by anchoralign.testing.rlds.",
        "fileFormat": "tfrecord",
        "moduleName": f"{builder_name}.{builder_name}_dataset_builder",
        "name": builder_name,
        "releaseNotes": {"1.0.0": "Initial release."},
        "splits": [{
            "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            "name": "train",
            "numBytes": str(total),
            "shardLengths": [str(c) for c in shard_sizes],
        }],
        "version": version,
    }
    (out / "dataset_info.json").write_text(json.dumps(info, indent=2))
    (out / "features.json").write_text(json.dumps(libero_features_json(image_size), indent=4))
    return LiberoFixture(out, episodes, paths)
