"""The frame format: msgpack with numpy arrays packed exactly as openpi's `msgpack_numpy` packs them.

An array is the map {b"__ndarray__": True, b"data": <raw bytes, C order>, b"dtype": <dtype.str,
e.g. "|u1", "<f4">, b"shape": [..]}; a numpy scalar is {b"__npgeneric__": True, b"data": <item>,
b"dtype": <dtype.str>}. Everything else is plain msgpack (maps, lists, str, bytes, numbers).
(openpi-client pins numpy<2, so it is not a dependency; tests/test_serving.py drives the server with
its `WebsocketClientPolicy` when it is installed.)

Decoding is stricter than openpi's, because the server reads frames from the network: object,
void and complex dtypes are refused (they are never data an observation needs, and object arrays
are how numpy formats smuggle pickles), the byte count must match shape x itemsize, and errors are
`WireError`s that say which field was wrong.
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = ("V", "O", "c")
MAX_NDIM = 8


class WireError(ValueError):
    """A frame that is not a valid message; the text goes back to the client."""


def _pack(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise WireError(f"cannot send an array of dtype {obj.dtype} (object, void and complex are not on the wire)")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _dtype(code: Any) -> np.dtype:
    try:
        dt = np.dtype(code if isinstance(code, str) else bytes(code).decode("ascii"))
    except (TypeError, ValueError, UnicodeDecodeError) as e:
        raise WireError(f"array dtype {code!r} is not a numpy dtype string ({e})") from e
    if dt.kind in _REFUSED_KINDS:
        raise WireError(f"array dtype {dt} is refused (object, void and complex arrays are not accepted)")
    return dt


def _unpack(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        dt = _dtype(obj.get(b"dtype"))
        shape = obj.get(b"shape")
        data = obj.get(b"data")
        if not isinstance(shape, (list, tuple)) or len(shape) > MAX_NDIM or not all(
                isinstance(s, int) and s >= 0 for s in shape):
            raise WireError(f"array shape {shape!r} must be a list of at most {MAX_NDIM} non-negative ints")
        if not isinstance(data, bytes):
            raise WireError(f"array data must be bytes, got {type(data).__name__}")
        n = math.prod(shape) * dt.itemsize  # Python ints: a crafted shape cannot overflow into a match
        if n != len(data):
            raise WireError(f"array of shape {list(shape)} and dtype {dt} needs {n} bytes, the frame has {len(data)}")
        return np.frombuffer(data, dtype=dt).reshape(shape)
    if b"__npgeneric__" in obj:
        return _dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def packb(obj: Any) -> bytes:
    return msgpack.packb(obj, default=_pack)


def unpackb(data: bytes) -> Any:
    """A frame -> Python objects with numpy arrays; WireError for anything that is not a valid frame."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack)
    except WireError:
        raise
    except (msgpack.exceptions.ExtraData, msgpack.exceptions.FormatError, msgpack.exceptions.StackError,
            ValueError, TypeError) as e:
        raise WireError(f"the frame is not a msgpack message ({type(e).__name__}: {e})") from e
