"""TFRecord files without TensorFlow: framing, CRC checks, a writer and a random-access index.

A TFRecord file is a plain concatenation of records, each framed as

    uint64 length (little-endian) | uint32 masked_crc32c(length bytes) | data | uint32 masked_crc32c(data)

with ``masked(c) = ((c >> 15) | (c << 17)) + 0xA282EAD8 (mod 2**32)``. TensorFlow's reader checks both
CRCs; the popular ``tfrecord`` PyPI package does not, so a flipped bit there silently becomes a broken
episode. Here every read verifies both, and errors name the file, the record index and its byte offset.
"""

from __future__ import annotations

import hashlib
import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Iterator

import crc32c as _crc32c
import numpy as np

from anchoralign.data.episodes import DatasetFormatError

_HEADER = struct.Struct("<QI")  # length, masked crc of the 8 length bytes
_FOOTER = struct.Struct("<I")
_MASK_DELTA = 0xA282EAD8
# Stored index files carry this tag; bump it if the index layout changes.
_INDEX_VERSION = "v1"


class TFRecordError(DatasetFormatError):
    """A TFRecord file is corrupt or truncated. The message names the file, record and byte offset."""

    def __init__(self, path, record_index: int | None, offset: int, problem: str):
        self.record_index = record_index
        self.offset = offset
        where = f"byte offset {offset}"
        if record_index is not None:
            where = f"record {record_index} ({where})"
        super().__init__(
            path, where, f"corrupt TFRecord: {problem}",
            "the file is damaged or incomplete; re-download or re-generate this shard",
        )


def masked_crc32c(data: bytes) -> int:
    crc = _crc32c.crc32c(data)
    return (((crc >> 15) | (crc << 17)) + _MASK_DELTA) & 0xFFFFFFFF


def _bad(path: Path | str, index: int, offset: int, what: str) -> TFRecordError:
    return TFRecordError(path, index, offset, what)


def _read_header(f: BinaryIO, path, index: int, offset: int, file_size: int) -> int | None:
    """Read and check one record header at ``offset``; returns the data length (None at a clean EOF)."""
    head = f.read(12)
    if not head:
        return None
    if len(head) < 12:
        raise _bad(path, index, offset, f"truncated header ({len(head)} of 12 bytes)")
    length, length_crc = _HEADER.unpack(head)
    if masked_crc32c(head[:8]) != length_crc:
        raise _bad(path, index, offset, "length CRC mismatch (the record length field is damaged)")
    end = offset + 12 + length + 4
    if end > file_size:
        raise _bad(path, index, offset, f"truncated record (needs {end} bytes, file has {file_size})")
    return length


def _read_body(f: BinaryIO, path, index: int, offset: int, length: int, verify: bool) -> bytes:
    data = f.read(length)
    foot = f.read(4)
    if len(data) < length or len(foot) < 4:
        raise _bad(path, index, offset, "truncated record data")
    if verify:
        (stored,) = _FOOTER.unpack(foot)
        computed = masked_crc32c(data)
        if stored != computed:
            raise _bad(
                path, index, offset, f"data CRC mismatch (stored 0x{stored:08x}, computed 0x{computed:08x})"
            )
    return data


def iter_records(path: str | os.PathLike, verify: bool = True) -> Iterator[bytes]:
    """Yield every record's payload in file order, checking both CRCs (``verify=False`` skips the data CRC)."""
    path = Path(path)
    size = path.stat().st_size
    with open(path, "rb") as f:
        index, offset = 0, 0
        while True:
            length = _read_header(f, path, index, offset, size)
            if length is None:
                return
            yield _read_body(f, path, index, offset, length, verify)
            offset += 12 + length + 4
            index += 1


class TFRecordWriter:
    """Append records to a TFRecord file (used for fixtures, tests and any RLDS export)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f: BinaryIO | None = open(self.path, "wb")
        self.num_records = 0

    def write(self, data: bytes) -> None:
        if self._f is None:
            raise ValueError(f"TFRecordWriter for {self.path} is closed")
        length = struct.pack("<Q", len(data))
        self._f.write(length)
        self._f.write(_FOOTER.pack(masked_crc32c(length)))
        self._f.write(data)
        self._f.write(_FOOTER.pack(masked_crc32c(data)))
        self.num_records += 1

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __enter__(self) -> "TFRecordWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def scan_index(path: str | os.PathLike) -> np.ndarray:
    """One pass over the headers (seeking past payloads): ``[N, 2]`` int64 of (record offset, data length).

    Length CRCs and truncation are checked here; data CRCs are checked when a record is read.
    """
    path = Path(path)
    size = path.stat().st_size
    rows: list[tuple[int, int]] = []
    with open(path, "rb") as f:
        offset = 0
        while True:
            length = _read_header(f, path, len(rows), offset, size)
            if length is None:
                break
            rows.append((offset, length))
            offset += 12 + length + 4
            f.seek(offset)
    return np.asarray(rows, dtype=np.int64).reshape(-1, 2)


def default_cache_dir() -> Path:
    env = os.environ.get("ANCHORALIGN_CACHE_DIR")
    base = Path(env) if env else Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "anchoralign"
    return base / "rlds_cache"


def load_index(path: str | os.PathLike, cache_dir: str | os.PathLike | None = None) -> np.ndarray:
    """The record index of ``path``, cached on disk keyed by (absolute path, size, mtime).

    Dataset folders are often read-only, so the cache lives outside them (``ANCHORALIGN_CACHE_DIR`` or
    ``~/.cache/anchoralign``). A stale or unreadable cache entry is simply rebuilt.
    """
    path = Path(path).resolve()
    st = path.stat()
    key = hashlib.sha1(f"{_INDEX_VERSION}|{path}|{st.st_size}|{st.st_mtime_ns}".encode()).hexdigest()
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    entry = cache / f"{path.name}.{key[:16]}.npy"
    if entry.is_file():
        try:
            idx = np.load(entry, allow_pickle=False)
            if idx.ndim == 2 and idx.shape[1] == 2 and (len(idx) == 0 or idx[-1].sum() + 16 == st.st_size):
                return idx
        except (OSError, ValueError):
            pass
    idx = scan_index(path)
    try:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = entry.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, idx)
        os.replace(tmp, entry)
    except OSError:
        pass  # an unwritable cache only costs a rescan next time
    return idx


@dataclass
class TFRecordFile:
    """Random access to the records of one file. The handle opens lazily and reopens after a fork,
    so one instance can be shared by DataLoader workers."""

    path: Path
    index: np.ndarray  # [N, 2] (offset, length)
    verify: bool = True

    @classmethod
    def open(cls, path: str | os.PathLike, cache_dir=None, verify: bool = True) -> "TFRecordFile":
        return cls(Path(path), load_index(path, cache_dir), verify)

    def __post_init__(self) -> None:
        self._f: BinaryIO | None = None
        self._pid = -1

    def __len__(self) -> int:
        return len(self.index)

    def _handle(self) -> BinaryIO:
        if self._f is None or self._pid != os.getpid():
            self._f = open(self.path, "rb")
            self._pid = os.getpid()
        return self._f

    def __getitem__(self, i: int) -> bytes:
        if not 0 <= i < len(self.index):
            raise IndexError(f"record {i} out of range: {self.path} has {len(self.index)} records")
        offset, length = (int(v) for v in self.index[i])
        f = self._handle()
        f.seek(offset)
        got = _read_header(f, self.path, i, offset, offset + 16 + length)
        if got != length:
            raise _bad(self.path, i, offset, f"length {got} differs from the index ({length}); delete the index cache")
        return _read_body(f, self.path, i, offset, length, self.verify)

    def data_offset(self, i: int) -> int:
        """Where record ``i``'s payload starts in the file."""
        return int(self.index[i, 0]) + 12

    def read_span(self, offset: int, length: int) -> bytes:
        """``length`` bytes at an absolute file offset (a piece of a payload; no CRC covers it alone)."""
        f = self._handle()
        f.seek(offset)
        data = f.read(length)
        if len(data) != length:
            raise TFRecordError(self.path, None, offset, f"truncated: wanted {length} bytes, got {len(data)}")
        return data

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None

    def __getstate__(self):
        return {"path": self.path, "index": self.index, "verify": self.verify}

    def __setstate__(self, state) -> None:
        self.__dict__.update(state)
        self.__post_init__()
