"""TensorFlow's ``tf.train.Example`` protobuf without TensorFlow and without generated code.

The messages of ``tensorflow/core/example/{feature,example}.proto`` are declared here as a
``FileDescriptorProto`` in a private descriptor pool (so they never clash with a real TensorFlow
imported in the same process) and turned into classes with ``message_factory.GetMessageClass``.
The field numbers and types below are the wire contract; ``tests/test_rlds.py`` checks them against
hand-encoded bytes.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

_F = descriptor_pb2.FieldDescriptorProto


def _field(msg, name: str, number: int, ftype: int, label: int = _F.LABEL_OPTIONAL, type_name: str = "",
           packed: bool | None = None, oneof: int | None = None) -> None:
    f = msg.field.add(name=name, number=number, type=ftype, label=label)
    if type_name:
        f.type_name = type_name
    if packed is not None:
        f.options.packed = packed
    if oneof is not None:
        f.oneof_index = oneof
    f.json_name = "".join(p.capitalize() if i else p for i, p in enumerate(name.split("_")))


def _map_entry(msg, entry_name: str, value_type: str) -> None:
    entry = msg.nested_type.add(name=entry_name)
    entry.options.map_entry = True
    _field(entry, "key", 1, _F.TYPE_STRING)
    _field(entry, "value", 2, _F.TYPE_MESSAGE, type_name=value_type)


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fd = descriptor_pb2.FileDescriptorProto(name="anchoralign/tensorflow_example.proto", package="tensorflow",
                                            syntax="proto3")
    rep = _F.LABEL_REPEATED
    m = fd.message_type.add(name="BytesList")
    _field(m, "value", 1, _F.TYPE_BYTES, rep)
    m = fd.message_type.add(name="FloatList")
    _field(m, "value", 1, _F.TYPE_FLOAT, rep, packed=True)
    m = fd.message_type.add(name="Int64List")
    _field(m, "value", 1, _F.TYPE_INT64, rep, packed=True)
    m = fd.message_type.add(name="Feature")
    m.oneof_decl.add(name="kind")
    _field(m, "bytes_list", 1, _F.TYPE_MESSAGE, type_name=".tensorflow.BytesList", oneof=0)
    _field(m, "float_list", 2, _F.TYPE_MESSAGE, type_name=".tensorflow.FloatList", oneof=0)
    _field(m, "int64_list", 3, _F.TYPE_MESSAGE, type_name=".tensorflow.Int64List", oneof=0)
    m = fd.message_type.add(name="Features")
    _map_entry(m, "FeatureEntry", ".tensorflow.Feature")
    _field(m, "feature", 1, _F.TYPE_MESSAGE, rep, type_name=".tensorflow.Features.FeatureEntry")
    m = fd.message_type.add(name="FeatureList")
    _field(m, "feature", 1, _F.TYPE_MESSAGE, rep, type_name=".tensorflow.Feature")
    m = fd.message_type.add(name="FeatureLists")
    _map_entry(m, "FeatureListEntry", ".tensorflow.FeatureList")
    _field(m, "feature_list", 1, _F.TYPE_MESSAGE, rep, type_name=".tensorflow.FeatureLists.FeatureListEntry")
    m = fd.message_type.add(name="Example")
    _field(m, "features", 1, _F.TYPE_MESSAGE, type_name=".tensorflow.Features")
    m = fd.message_type.add(name="SequenceExample")
    _field(m, "context", 1, _F.TYPE_MESSAGE, type_name=".tensorflow.Features")
    _field(m, "feature_lists", 2, _F.TYPE_MESSAGE, type_name=".tensorflow.FeatureLists")
    return fd


_POOL = descriptor_pool.DescriptorPool()
_FILE = _POOL.Add(_file_descriptor())


def _cls(name: str):
    return message_factory.GetMessageClass(_POOL.FindMessageTypeByName(f"tensorflow.{name}"))


BytesList = _cls("BytesList")
FloatList = _cls("FloatList")
Int64List = _cls("Int64List")
Feature = _cls("Feature")
Features = _cls("Features")
FeatureList = _cls("FeatureList")
FeatureLists = _cls("FeatureLists")
Example = _cls("Example")
SequenceExample = _cls("SequenceExample")

# One decoded feature value: a list of bytes, or a 1-D float32 / int64 array.
FeatureValue = list | np.ndarray


def parse_example(data: bytes) -> dict[str, FeatureValue]:
    """Serialized ``Example`` → ``{key: list[bytes] | float32 array | int64 array}``.

    Bytes stay a list of Python ``bytes`` (never a fixed-width numpy array, which would strip trailing
    NULs from raw tensor buffers). A feature with no list set decodes as an empty list.
    """
    ex = Example()
    ex.ParseFromString(data)
    out: dict[str, FeatureValue] = {}
    for key, feat in ex.features.feature.items():
        kind = feat.WhichOneof("kind")
        if kind == "bytes_list":
            out[key] = list(feat.bytes_list.value)
        elif kind == "float_list":
            out[key] = np.asarray(feat.float_list.value, dtype=np.float32)
        elif kind == "int64_list":
            out[key] = np.asarray(feat.int64_list.value, dtype=np.int64)
        else:
            out[key] = []
    return out


def encode_example(features: Mapping[str, Sequence[bytes] | np.ndarray]) -> bytes:
    """``{key: list of bytes | float array | int/bool array}`` → serialized ``Example``.

    Float dtypes go to ``float_list`` (as float32, like TFDS), integer and bool dtypes to ``int64_list``,
    ``bytes``/``str`` sequences to ``bytes_list``.
    """
    ex = Example()
    fmap = ex.features.feature
    for key, value in features.items():
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            flat = value.reshape(-1)
            if value.dtype.kind == "f":
                fmap[key].float_list.value.extend(flat.astype(np.float32).tolist())
            else:
                fmap[key].int64_list.value.extend(flat.astype(np.int64).tolist())
        elif isinstance(value, (list, tuple)):
            items = [v.encode() if isinstance(v, str) else bytes(v) for v in value]
            fmap[key].bytes_list.value.extend(items)
        else:
            raise TypeError(
                f"encode_example: feature {key!r} is {type(value).__name__}; "
                "pass a numeric numpy array or a list of bytes/str"
            )
    return ex.SerializeToString(deterministic=True)


# ------------------------------------------------------------------------------ wire-level byte spans
# Random access to one frame should not parse a multi-MB episode. These few lines walk the wire format
# (https://protobuf.dev/programming-guides/encoding/) of Example → Features → map entry → Feature →
# BytesList and return where each bytes value sits inside the serialized record.


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if b < 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise ValueError("malformed varint")


def _fields(buf: memoryview, start: int, end: int):
    """Yield ``(field_number, value_start, value_end)`` for the length-delimited fields of one message."""
    pos = start
    while pos < end:
        tag, pos = _varint(buf, pos)
        wire = tag & 7
        if wire == 2:
            n, pos = _varint(buf, pos)
            if pos + n > end:
                raise ValueError("field runs past the end of its message")
            yield tag >> 3, pos, pos + n
            pos += n
        elif wire == 0:
            _, pos = _varint(buf, pos)
        elif wire == 1:
            pos += 8
        elif wire == 5:
            pos += 4
        else:
            raise ValueError(f"unsupported wire type {wire}")


def bytes_list_spans(data: bytes, keys: Sequence[str]) -> dict[str, list[tuple[int, int]]]:
    """``(start, length)`` inside ``data`` of every ``bytes_list`` value of the wanted feature keys."""
    buf, wanted, out = memoryview(data), set(keys), {}
    for f1, a1, b1 in _fields(buf, 0, len(buf)):  # Example.features
        if f1 != 1:
            continue
        for f2, a2, b2 in _fields(buf, a1, b1):  # Features.feature (map entries)
            if f2 != 1:
                continue
            key, value = None, None
            for f3, a3, b3 in _fields(buf, a2, b2):
                if f3 == 1:
                    key = bytes(buf[a3:b3]).decode("utf-8")
                elif f3 == 2:
                    value = (a3, b3)
            if key not in wanted or value is None:
                continue
            spans: list[tuple[int, int]] = []
            for f4, a4, b4 in _fields(buf, *value):  # Feature.bytes_list
                if f4 == 1:
                    spans.extend((a5, b5 - a5) for f5, a5, b5 in _fields(buf, a4, b4) if f5 == 1)
            out[key] = spans
    return out
