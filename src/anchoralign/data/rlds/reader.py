"""`RLDSEpisodeSource`: a TFDS-prepared RLDS builder dir as an `EpisodeSource`, in our conventions.

Layout (OpenVLA's ``modified_libero_rlds``)::

    <data_dir>/<name>/<version>/dataset_info.json
                                features.json
                                <dataset_info.name>-<split>.tfrecord-XXXXX-of-YYYYY

Shards are found from ``dataset_info.json["name"]`` (LIBERO-10's stem is ``liber_o10``, not the
directory name) and the split's ``filepathTemplate``; ``shardLengths`` must match both the number of
files and the number of records in each. One ``tf.train.Example`` holds one episode.

LIBERO standardisation (the defaults):

- action ``[7]`` = OSC delta pose (6, already in [-1, 1]) + gripper, raw ``-1`` = open, ``+1`` = close
  (robosuite's convention; ``gripper_convention="1_-1"``) → ours ``g = clip((a + 1) / 2, 0, 1)``, 1 = closed.
  (OpenVLA maps the same raw value to ``1 - clip(a, 0, 1)``, i.e. 1 = open.)
- state ``[8]`` = eef pos (3) + axis-angle (3) + gripper finger qpos (2): already ours.
- cameras ``image`` → ``front``, ``wrist_image`` → ``wrist``; instruction lower-cased (as OpenVLA does).
- Images are kept exactly as stored. The LIBERO RLDS frames were saved **rotated 180°** relative to the
  simulator's renders, so evaluation in LIBERO must rotate sim frames (``img[::-1, ::-1]``) to match.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
from tqdm.auto import tqdm

from anchoralign.data.episodes import DatasetFormatError, map_gripper, validate_episode_arrays
from anchoralign.data.rlds.example import bytes_list_spans, parse_example
from anchoralign.data.rlds.features import (IMAGE, TENSOR, TEXT, RLDSFeatures, decode_image, decode_tensor,
                                            decode_text, num_steps, parse_features_json)
from anchoralign.data.schema import ACTION_DIM, CAMERAS, PROPRIO_DIM
from anchoralign.data.rlds.tfrecord import TFRecordFile, default_cache_dir, load_index

_NUMERIC_VERSION = "v2"

LIBERO_CAMERAS = {"front": "steps/observation/image", "wrist": "steps/observation/wrist_image"}


@dataclass(frozen=True)
class RLDSKeyMap:
    """Which flattened Example keys hold what, and how they map into our conventions."""

    cameras: dict[str, str]  # our camera name -> Image feature key, front first
    state_key: str
    action_key: str
    instruction_key: str
    gripper_convention: str  # see episodes.map_gripper: "<value when closed>_<value when open>"
    action_indices: tuple[int, ...] | None  # explicit picks when the source action is not 7-d
    state_indices: tuple[int, ...] | None  # ... or the state not 8-d
    lowercase_instruction: bool


def resolve_builder_dir(root: str | Path, name: str | None = None, version: str | None = None) -> Path:
    """``root`` may be the builder dir itself, ``<data_dir>/<name>`` or ``<data_dir>`` with ``name``.

    Without ``version`` the highest version folder holding a dataset_info.json is used.
    """
    root = Path(root).expanduser()
    if (root / "dataset_info.json").is_file():
        return root
    base = root / name if name else root
    if version:
        cand = base / version
        if (cand / "dataset_info.json").is_file():
            return cand
    else:
        found = sorted((p for p in base.glob("*/dataset_info.json")), key=lambda p: _version_key(p.parent.name))
        if found:
            return found[-1].parent
    raise DatasetFormatError(
        base / (version or "<version>") / "dataset_info.json", "dataset_info.json", "file missing",
        "set data.root to a TFDS builder dir (<data_dir>/<name>/<version>/) or to <data_dir> with data.name")


def _version_key(v: str) -> tuple:
    return tuple(int(p) if p.isdigit() else -1 for p in v.split("."))


def _shard_paths(builder: Path, info: Mapping[str, Any], split: str) -> tuple[list[Path], list[int]]:
    info_path = builder / "dataset_info.json"
    splits = {s.get("name"): s for s in info.get("splits", [])}
    if split not in splits:
        raise DatasetFormatError(info_path, "splits", f"no split {split!r} (has {sorted(splits)})",
                                 "set data.split to one of those")
    sp = splits[split]
    try:
        lengths = [int(x) for x in sp["shardLengths"]]
    except (KeyError, TypeError, ValueError):
        raise DatasetFormatError(info_path, f"splits[{split}].shardLengths", "missing or not a list of integers")
    name = info.get("name")
    if not name:
        raise DatasetFormatError(info_path, "name", "missing (it is the stem of the shard file names)")
    fmt = info.get("fileFormat", "tfrecord")
    if fmt != "tfrecord":
        raise DatasetFormatError(info_path, "fileFormat", f"{fmt!r} is not supported", "only tfrecord shards are read")
    template = sp.get("filepathTemplate") or "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}"
    n = len(lengths)
    paths = [builder / template.format(DATASET=name, SPLIT=split, FILEFORMAT=fmt,
                                       SHARD_X_OF_Y=f"{i:05d}-of-{n:05d}", SHARD_INDEX=f"{i:05d}", NUM_SHARDS=n)
             for i in range(n)]
    on_disk = sorted(builder.glob(f"{name}-{split}.{fmt}-*"))
    missing = [p.name for p in paths if not p.is_file()]
    extra = sorted({p.name for p in on_disk} - {p.name for p in paths})
    if missing or extra:
        raise DatasetFormatError(
            info_path, f"splits[{split}].shardLengths",
            f"lists {n} shards of '{name}', but {len(on_disk)} files match {name}-{split}.{fmt}-*"
            + (f"; missing: {missing[:3]}" if missing else "") + (f"; unexpected: {extra[:3]}" if extra else ""),
            "the download is incomplete or mixed with another version; re-download the builder dir")
    return paths, lengths


class RLDSEpisodeSource:
    """An RLDS (TFDS) builder dir as episodes in the project conventions (see the module docstring).

    Construction is cheap and checks the layout (dataset_info.json, features.json, shard files, record
    counts per shard) so a malformed download fails before training. The first use makes one pass over
    all records (CRC-checked), keeping actions/states/instructions and the byte span of every stored frame
    (cached on disk); ``frame_images`` then reads just that step's encoded frames (the record CRC covers
    the whole record, so those small reads rely on the first pass's check). Other features come from
    parsing whole records, the last ``cache_episodes`` of which are kept per process.

    Args:
        root: the builder dir (``<data_dir>/<name>/<version>``), ``<data_dir>/<name>``, or ``<data_dir>``
            with ``name``; ``version`` picks a version folder (default: the highest).
        split: a split of dataset_info.json (LIBERO has only ``train``).
        cameras: project camera → Image feature key, ``front`` first (``wrist`` optional).
        state_key, action_key, instruction_key: flattened Example keys ("steps/...").
        action_indices, state_indices: 7 / 8 source indices when the source is not 7-D / 8-D.
        gripper_convention: the source's gripper encoding (`episodes.map_gripper`); LIBERO raw is ``1_-1``.
        lowercase_instruction: lower-case the instruction (OpenVLA's LIBERO transform does).
        fps: control rate (not stored in RLDS; LIBERO runs at 20 Hz).
        decode_size: JPEG draft decoding down to the smallest 1/2^k scale whose sides are ``>= decode_size``
            (set it to the training image size); ``None`` decodes full frames.
        cache_episodes: parsed episodes kept per process.
        cache_dir: where offset indexes and the numeric cache live (default ``$ANCHORALIGN_CACHE_DIR``
            or ``~/.cache/anchoralign/rlds_cache``).
        verify_crc: check each record's data CRC on read (the length CRC is always checked).
    """

    def __init__(
        self,
        root: str | os.PathLike,
        name: str | None = None,
        version: str | None = None,
        split: str = "train",
        cameras: Mapping[str, str] | None = None,
        state_key: str = "steps/observation/state",
        action_key: str = "steps/action",
        instruction_key: str = "steps/language_instruction",
        action_indices: Sequence[int] | None = None,
        state_indices: Sequence[int] | None = None,
        gripper_convention: str = "1_-1",
        lowercase_instruction: bool = True,
        fps: float = 20.0,
        decode_size: int | None = None,
        cache_episodes: int = 8,
        cache_dir: str | os.PathLike | None = None,
        verify_crc: bool = True,
    ):
        self.builder_dir = resolve_builder_dir(root, name, version)
        self.split = split
        cameras = dict(cameras) if cameras is not None else dict(LIBERO_CAMERAS)
        if list(cameras) != list(CAMERAS[: len(cameras)]) or not cameras:
            raise ValueError(f"cameras must map {CAMERAS} (in that order, wrist optional) to RLDS image keys; "
                             f"got {list(cameras)}")
        map_gripper(np.zeros(1, np.float32), gripper_convention)  # validates the name early
        self.keys = RLDSKeyMap(
            cameras, state_key, action_key, instruction_key, gripper_convention,
            tuple(int(i) for i in action_indices) if action_indices is not None else None,
            tuple(int(i) for i in state_indices) if state_indices is not None else None,
            bool(lowercase_instruction))
        self._fps = float(fps)
        self.cache_episodes = max(int(cache_episodes), 1)
        self.decode_size = int(decode_size) if decode_size else None
        info_path = self.builder_dir / "dataset_info.json"
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as e:
            raise DatasetFormatError(info_path, "dataset_info.json", f"not valid JSON ({e})") from None
        self.features: RLDSFeatures = parse_features_json(self.builder_dir / "features.json")
        self._check_keys()
        paths, lengths = _shard_paths(self.builder_dir, self.info, split)
        self._files: list[TFRecordFile] = []
        for p, n in zip(paths, lengths):
            idx = load_index(p, cache_dir)
            if len(idx) != n:
                raise DatasetFormatError(p, f"splits[{split}].shardLengths",
                                         f"dataset_info.json says {n} episodes, the file holds {len(idx)} records",
                                         "the shard is incomplete or dataset_info.json is stale; re-download")
            self._files.append(TFRecordFile(p, idx, verify_crc))
        self._ep_file = np.repeat(np.arange(len(lengths)), lengths)
        self._ep_record = np.concatenate([np.arange(n) for n in lengths]) if lengths else np.zeros(0, int)
        self._cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
        self._num: dict[str, np.ndarray] | None = None
        self._cache: OrderedDict[int, dict] = OrderedDict()

    # --------------------------------------------------------------------------------- checks
    def _check_keys(self) -> None:
        f, k = self.features, self.keys
        for cam, key in k.cameras.items():
            if f[key].kind != IMAGE:
                raise DatasetFormatError(f.path, key, f"camera '{cam}' must be an Image feature, is {f[key].kind}")
        for role, key, dim, idx in (("action", k.action_key, ACTION_DIM, k.action_indices),
                                    ("state", k.state_key, PROPRIO_DIM, k.state_indices)):
            spec = f[key]
            if spec.kind != TENSOR or len(spec.shape) != 1:
                raise DatasetFormatError(f.path, key, f"the {role} must be a 1-D tensor, is {spec.kind} {spec.shape}")
            if idx is None and spec.shape[0] != dim:
                raise DatasetFormatError(
                    f.path, key, f"{role} has dimension {spec.shape[0]}, ours is {dim}",
                    f"give an explicit mapping: data.source.{role}_indices=[{dim} source indices]")
            if idx is not None and (len(idx) != dim or not all(0 <= i < spec.shape[0] for i in idx)):
                raise DatasetFormatError(f.path, key, f"{role}_indices {idx} must be {dim} indices into {spec.shape}")
        if f[k.instruction_key].kind != TEXT:
            raise DatasetFormatError(f.path, k.instruction_key, "the instruction must be a Text feature")

    # --------------------------------------------------------------------------------- protocol
    @property
    def source_path(self) -> Path:
        return self.builder_dir

    @property
    def num_episodes(self) -> int:
        return len(self._ep_file)

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(self.keys.cameras)

    def episode_length(self, ep: int) -> int:
        return int(self._numeric()["lengths"][self._check_ep(ep)])

    def instruction(self, ep: int) -> str:
        return str(self._numeric()["instructions"][self._check_ep(ep)])

    def actions(self, ep: int) -> np.ndarray:
        n = self._numeric()
        a, b = n["offsets"][self._check_ep(ep)], n["offsets"][ep + 1]
        return n["actions"][a:b].copy()

    def states(self, ep: int) -> np.ndarray:
        n = self._numeric()
        a, b = n["offsets"][self._check_ep(ep)], n["offsets"][ep + 1]
        return n["states"][a:b].copy()

    def frame_images(self, ep: int, t: int) -> dict[str, np.ndarray]:
        n = self._numeric()
        T = int(n["lengths"][self._check_ep(ep)])
        if not 0 <= t < T:
            raise IndexError(f"step {t} out of range for episode {ep} of length {T}")
        where, cams = self._where(ep), self.keys.cameras
        if "frame_spans" in n:  # read just this step's encoded frames (tens of kB, not the whole episode)
            f = self._files[self._ep_file[ep]]
            spans = n["frame_spans"][n["offsets"][ep] + t]
            data = [f.read_span(int(o), int(ln)) for o, ln in spans]
        else:
            raw = self._raw(ep)
            data = [raw[key][t] for key in cams.values()]
        return {cam: decode_image(self.features[key], b, where, self.decode_size)
                for (cam, key), b in zip(cams.items(), data)}

    # --------------------------------------------------------------------------------- extras
    def encoded_frames(self, ep: int, camera: str) -> list[bytes]:
        """The stored (JPEG/PNG) bytes of every step of one camera, undecoded."""
        return list(self._raw(ep)[self.keys.cameras[camera]])

    def episode_images(self, ep: int) -> dict[str, np.ndarray]:
        """All frames of an episode, camera → ``uint8 [T, H, W, 3]``."""
        raw, where = self._raw(ep), self._where(ep)
        return {cam: np.stack([decode_image(self.features[key], b, where) for b in raw[key]])
                for cam, key in self.keys.cameras.items()}

    def step_feature(self, ep: int, key: str) -> np.ndarray | list[str]:
        """Any feature of one episode decoded by its features.json spec (e.g. ``steps/is_last``)."""
        spec, raw = self.features[key], self._raw(ep)
        if spec.kind == TEXT:
            return decode_text(raw.get(key, []))
        if spec.kind == IMAGE:
            return [decode_image(spec, b, self._where(ep)) for b in raw.get(key, [])]
        return decode_tensor(spec, raw.get(key, []), self._where(ep))

    def __len__(self) -> int:
        return self.num_episodes

    def __repr__(self) -> str:
        return f"RLDSEpisodeSource({str(self.builder_dir)!r}, split={self.split!r}, episodes={self.num_episodes})"

    # --------------------------------------------------------------------------------- internals
    def _where(self, ep: int) -> str:
        f = self._files[self._ep_file[ep]]
        return f"{f.path} (episode {ep} = record {self._ep_record[ep]})"

    def _raw(self, ep: int) -> dict:
        hit = self._cache.get(self._check_ep(ep))
        if hit is not None:
            self._cache.move_to_end(ep)
            return hit
        return self._remember(ep, parse_example(self._files[self._ep_file[ep]][int(self._ep_record[ep])]))

    def _remember(self, ep: int, raw: dict) -> dict:
        self._cache[ep] = raw
        self._cache.move_to_end(ep)
        while len(self._cache) > self.cache_episodes:
            self._cache.popitem(last=False)
        return raw

    def _check_ep(self, ep: int) -> int:
        if not 0 <= ep < self.num_episodes:
            raise IndexError(f"episode {ep} out of range: {self.builder_dir} has {self.num_episodes}")
        return ep

    def _frame_spans(self, ep: int, rec: bytes, raw: dict) -> np.ndarray | None:
        """``[T, n_cams, 2]`` absolute (file offset, length) of each stored frame, checked against the parsed
        values; None if the record's encoding is not the plain one we can walk (then frames come from
        parsing whole records)."""
        f, rec_i = self._files[self._ep_file[ep]], int(self._ep_record[ep])
        keys = list(self.keys.cameras.values())
        try:
            spans = bytes_list_spans(rec, keys)
        except ValueError:
            return None
        if any(len(spans.get(k, ())) != len(raw[k]) for k in keys):
            return None
        for k in keys:  # bytes slices compare with memcmp (memoryview == bytes goes item by item)
            if any(rec[o:o + ln] != v for (o, ln), v in zip(spans[k], raw[k])):
                return None
        out = np.array([spans[k] for k in keys], dtype=np.int64).reshape(len(keys), -1, 2).transpose(1, 0, 2).copy()
        out[..., 0] += f.data_offset(rec_i)
        return out

    def _decode_numeric(self, ep: int) -> tuple[np.ndarray, np.ndarray, str]:
        """Actions, states and instruction of one episode, mapped into our conventions."""
        raw, where, k, f = self._raw(ep), self._where(ep), self.keys, self.features
        for key in [k.action_key, k.state_key, k.instruction_key, *k.cameras.values()]:
            if key not in raw:
                raise DatasetFormatError(where, key, "feature missing from this episode's record")
        T = num_steps(f[k.action_key], raw[k.action_key], where)
        for key in [k.state_key, k.instruction_key, *k.cameras.values()]:
            n = num_steps(f[key], raw[key], where)
            if n != T:
                raise DatasetFormatError(where, key, f"{n} steps, but {k.action_key} has {T}")
        act = decode_tensor(f[k.action_key], raw[k.action_key], where).astype(np.float32)
        st = decode_tensor(f[k.state_key], raw[k.state_key], where).astype(np.float32)
        if k.action_indices is not None:
            act = act[:, k.action_indices]
        if k.state_indices is not None:
            st = st[:, k.state_indices]
        act = np.ascontiguousarray(act)
        act[:, 6] = map_gripper(act[:, 6], k.gripper_convention)
        texts = decode_text(raw[k.instruction_key])
        instr = texts[0].strip() if texts else ""
        if k.lowercase_instruction:
            instr = instr.lower()
        for name, arr in (("action", act), ("state", st)):
            bad = ~np.isfinite(arr)
            if bad.any():
                t, d = np.argwhere(bad)[0]
                raise DatasetFormatError(where, k.action_key if name == "action" else k.state_key,
                                         f"non-finite value (NaN/inf) at step {t}, dim {d}",
                                         "clean or drop that episode before training")
        return act, st, instr

    def _numeric_cache_file(self) -> Path:
        parts = [_NUMERIC_VERSION, str(self.builder_dir.resolve()), self.split, repr(self.keys)]
        parts += [f"{f.path.name}:{f.path.stat().st_size}:{f.path.stat().st_mtime_ns}" for f in self._files]
        key = hashlib.sha1("|".join(parts).encode()).hexdigest()[:16]
        return self._cache_dir / f"rlds_numeric.{self.builder_dir.parent.name}.{key}.npz"

    def _numeric(self) -> dict[str, np.ndarray]:
        """Actions/states/lengths/instructions of every episode: one pass over the records on first use,
        then cached on disk (small: ~10 MB for LIBERO-10's 101k steps), so restarts and DataLoader workers skip the scan."""
        if self._num is not None:
            return self._num
        path = self._numeric_cache_file()
        if path.is_file():
            try:
                with np.load(path, allow_pickle=False) as z:
                    num = {k: z[k] for k in z.files}
                if len(num["lengths"]) == self.num_episodes:
                    self._num = num
                    return num
            except (OSError, ValueError, KeyError):
                pass
        acts, sts, instrs, spans = [], [], [], []
        for ep in tqdm(range(self.num_episodes), desc=f"indexing {self.builder_dir.parent.name}",
                       disable=self.num_episodes < 50, leave=False):
            rec = self._files[self._ep_file[ep]][int(self._ep_record[ep])]  # CRC-checked
            raw = self._remember(ep, parse_example(rec))
            a, s, i = self._decode_numeric(ep)
            acts.append(a), sts.append(s), instrs.append(i)
            spans.append(self._frame_spans(ep, rec, raw))
        lengths = np.array([len(a) for a in acts], dtype=np.int64)
        num = {
            "lengths": lengths,
            "offsets": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            "actions": np.concatenate(acts) if acts else np.zeros((0, 7), np.float32),
            "states": np.concatenate(sts) if sts else np.zeros((0, 8), np.float32),
            "instructions": np.array(instrs, dtype=str),
        }
        if spans and all(sp is not None for sp in spans):
            num["frame_spans"] = np.concatenate(spans)
        self._num = num
        try:
            for ep in range(self.num_episodes):  # the shape checks every reader shares
                a, b = num["offsets"][ep], num["offsets"][ep + 1]
                validate_episode_arrays(self, ep, num["actions"][a:b], num["states"][a:b])
        except DatasetFormatError:
            self._num = None
            raise
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp.npz")
            np.savez(tmp, **num)
            os.replace(tmp, path)
        except OSError:
            pass  # unwritable cache: the next start rescans
        return num

    def __getstate__(self):
        # Workers get a fresh parse cache; file handles reopen lazily (TFRecordFile handles that).
        state = self.__dict__.copy()
        state["_cache"] = OrderedDict()
        return state

