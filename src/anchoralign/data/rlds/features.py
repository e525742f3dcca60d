"""TFDS ``features.json`` → a flat feature spec, and decoding of one RLDS episode ``Example``.

``features.json`` is the JSON form of TFDS's FeatureConnector tree (``FeaturesDict``, ``Dataset`` /
``Sequence``, ``Image``, ``Tensor``, ``Scalar``, ``Text``). TFDS flattens that tree into the keys of one
``tf.train.Example`` per episode, joined with "/" (``steps/observation/image``). Under a ``Dataset`` every
step-level value is stacked over the T steps of the episode:

- Image: a ``bytes_list`` of T encoded images (jpeg/png);
- Tensor/Scalar with encoding ``none``: floats in a ``float_list`` (T × prod(shape)), bools and ints in an
  ``int64_list``;
- Tensor with encoding ``bytes``/``zlib``: a ``bytes_list`` of T raw little-endian (zlib-compressed) buffers;
- Text: a ``bytes_list`` of T UTF-8 strings.
"""

from __future__ import annotations

import io
import json
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

import numpy as np
from PIL import Image

from anchoralign.data.episodes import DatasetFormatError
from anchoralign.data.rlds.example import FeatureValue

IMAGE, TENSOR, TEXT = "image", "tensor", "text"
# features.json dtype names → numpy; TFDS writes numpy names ("float32", "bool", "uint8", ...).
_STRING_DTYPES = {"string", "str", "object", "bytes"}


@dataclass(frozen=True)
class FeatureSpec:
    """One leaf of the features tree, by its flattened Example key."""

    key: str  # e.g. "steps/observation/image"
    kind: str  # IMAGE | TENSOR | TEXT
    shape: tuple[int, ...]  # per step (or per episode outside `steps`); -1 = unknown
    dtype: str  # numpy dtype name, or "string"
    encoding: str  # IMAGE: "jpeg" | "png"; TENSOR: "none" | "bytes" | "zlib"; TEXT: ""
    sequence: str | None  # the Dataset/Sequence prefix it is stacked under ("steps"), None at episode level

    @property
    def size(self) -> int:
        return int(np.prod(self.shape)) if self.shape else 1


@dataclass(frozen=True)
class RLDSFeatures:
    """All leaves of a features.json, keyed by flattened key."""

    specs: dict[str, FeatureSpec]
    path: Path

    def __getitem__(self, key: str) -> FeatureSpec:
        try:
            return self.specs[key]
        except KeyError:
            raise DatasetFormatError(
                self.path, key, "feature not in the dataset",
                f"pick one of {sorted(self.specs)} in the data config's key map",
            ) from None

    def __contains__(self, key: str) -> bool:
        return key in self.specs

    def step_keys(self, sequence: str = "steps") -> list[str]:
        return [k for k, s in self.specs.items() if s.sequence == sequence]


def _kind_of(node: Mapping[str, Any]) -> str:
    """The node's type, from its content key (pythonClassName is optional in hand-written files)."""
    cls = node.get("pythonClassName", "")
    for content, kind in (("featuresDict", "dict"), ("sequence", "sequence"), ("image", IMAGE),
                          ("tensor", TENSOR), ("text", TEXT)):
        if content in node:
            return kind
    raise ValueError(f"unsupported TFDS feature type {cls or sorted(node)!r}")


def _shape(node: Mapping[str, Any]) -> tuple[int, ...]:
    dims = node.get("shape", {}).get("dimensions", [])
    return tuple(int(d) if d is not None else -1 for d in dims)


def _walk(node: Mapping[str, Any], prefix: str, sequence: str | None, out: dict[str, FeatureSpec], path: Path):
    try:
        kind = _kind_of(node)
    except ValueError as e:
        raise DatasetFormatError(path, prefix or "<root>", str(e),
                                 "only FeaturesDict, Dataset/Sequence, Image, Tensor, Scalar and Text are supported")
    if kind == "dict":
        for name, child in node["featuresDict"].get("features", {}).items():
            _walk(child, f"{prefix}/{name}" if prefix else name, sequence, out, path)
    elif kind == "sequence":
        if sequence is not None:
            raise DatasetFormatError(path, prefix, "nested Dataset/Sequence features are not supported")
        _walk(node["sequence"]["feature"], prefix, prefix, out, path)
    elif kind == IMAGE:
        img = node["image"]
        out[prefix] = FeatureSpec(prefix, IMAGE, _shape(img), img.get("dtype", "uint8"),
                                  (img.get("encodingFormat") or "png").lower(), sequence)
    elif kind == TENSOR:
        t = node["tensor"]
        out[prefix] = FeatureSpec(prefix, TENSOR, _shape(t), t.get("dtype", "float32"),
                                  (t.get("encoding") or "none").lower(), sequence)
    else:
        out[prefix] = FeatureSpec(prefix, TEXT, (), "string", "", sequence)


def parse_features_json(source: str | Path | Mapping[str, Any]) -> RLDSFeatures:
    """Read a TFDS features.json (a path, or the already-loaded dict) into an :class:`RLDSFeatures`."""
    if isinstance(source, Mapping):
        tree, path = source, Path("<features.json>")
    else:
        path = Path(source)
        try:
            tree = json.loads(path.read_text())
        except FileNotFoundError:
            raise DatasetFormatError(path, "features.json", "file missing",
                                     "point data.root at a TFDS builder dir (<name>/<version>/)") from None
        except json.JSONDecodeError as e:
            raise DatasetFormatError(path, "features.json", f"not valid JSON ({e})") from None
    specs: dict[str, FeatureSpec] = {}
    _walk(tree, "", None, specs, path)
    return RLDSFeatures(specs, path)


# --------------------------------------------------------------------------------------------- decoding


def _np_dtype(spec: FeatureSpec) -> np.dtype:
    try:
        return np.dtype(spec.dtype)
    except TypeError:
        raise DatasetFormatError("features.json", spec.key, f"unknown dtype {spec.dtype!r}") from None


def num_steps(spec: FeatureSpec, value: FeatureValue, where: str | Path) -> int:
    """How many steps a stacked value holds (one list element per step, or T × prod(shape) numbers)."""
    if isinstance(value, list):
        return len(value)
    if spec.kind != TENSOR or spec.encoding != "none" or -1 in spec.shape:
        raise DatasetFormatError(where, spec.key, f"{spec.kind}/{spec.encoding} feature stored as a numeric list")
    n, size = len(value), spec.size
    if size == 0 or n % size:
        raise DatasetFormatError(where, spec.key, f"{n} values do not split into steps of shape {spec.shape}")
    return n // size


def decode_tensor(spec: FeatureSpec, value: FeatureValue, where: str | Path) -> np.ndarray:
    """A stacked Tensor/Scalar value → ``[T, *shape]`` of the spec's dtype (or ``shape`` at episode level)."""
    lead = () if spec.sequence is None else (-1,)
    if spec.dtype in _STRING_DTYPES:
        return np.asarray(value, dtype=object)
    dtype = _np_dtype(spec)
    if spec.encoding == "none":
        if isinstance(value, list):
            if value:  # a feature TFDS wrote with no list set has no values at all
                raise DatasetFormatError(where, spec.key, "expected a numeric list, got bytes")
            value = np.zeros(0, dtype=dtype)
        if -1 in spec.shape:
            raise DatasetFormatError(where, spec.key, f"variable shape {spec.shape} is not supported",
                                     "re-export the dataset with fixed-shape tensors")
        arr = value.astype(dtype) if value.dtype != dtype else value
        return arr.reshape(lead + spec.shape) if spec.sequence is not None else arr.reshape(spec.shape)
    if spec.encoding in ("bytes", "zlib"):
        if not isinstance(value, list):
            raise DatasetFormatError(where, spec.key, f"encoding '{spec.encoding}' must be stored as bytes")
        bufs = [zlib.decompress(b) if spec.encoding == "zlib" else b for b in value]
        shape = tuple(spec.shape)
        steps = [np.frombuffer(b, dtype=dtype.newbyteorder("<")).astype(dtype).reshape(shape) for b in bufs]
        if spec.sequence is None:
            return steps[0]
        return np.stack(steps) if steps else np.zeros((0,) + shape, dtype=dtype)
    raise DatasetFormatError(where, spec.key, f"unknown tensor encoding {spec.encoding!r}",
                             "expected one of none, bytes, zlib")


def decode_text(value: FeatureValue) -> list[str]:
    return [b.decode("utf-8") for b in value]


def decode_image(spec: FeatureSpec, data: bytes, where: str | Path = "", draft_size: int | None = None) -> np.ndarray:
    """One encoded image → ``uint8 [H, W, C]`` (C from the spec; grey images keep a channel axis).

    ``draft_size`` lets the JPEG decoder scale down by 1/2, 1/4 or 1/8 in the DCT domain while keeping
    both sides ``>= draft_size`` (256 px → 64 px decodes ~3.5x faster); the exact resize happens later.
    """
    try:
        with Image.open(io.BytesIO(data)) as im:
            if draft_size and spec.encoding == "jpeg":
                im.draft(im.mode, (draft_size, draft_size))
            arr = np.array(im)  # a writable copy (torch.from_numpy warns on read-only arrays)
    except Exception as e:  # Pillow raises several types for bad data
        raise DatasetFormatError(where, spec.key, f"cannot decode {spec.encoding} image ({e})") from None
    if arr.ndim == 2:
        arr = arr[:, :, None]
    want = spec.shape
    got = arr.shape if not draft_size else (-1, -1, arr.shape[2])
    if len(want) == 3 and any(w not in (-1, g) and g != -1 for w, g in zip(want, got)):
        raise DatasetFormatError(where, spec.key, f"image decoded to {arr.shape}, features.json says {want}")
    return arr
