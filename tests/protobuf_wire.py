"""A protobuf decoder for tests, written from the protobuf encoding specification
(protobuf.dev/programming-guides/encoding: varints, wire types 0/1/2/5, packed repeated
scalars) and the field numbers of google/protobuf/descriptor.proto.  It decodes a message
by the FileDescriptorSet a server advertises with it (Foxglove's ``schema`` of encoding
``protobuf``), so the test reads the schema's field names, not numbers of our own.

The project has no protobuf dependency; this reads what the foxglove SDK encodes.
"""

from __future__ import annotations

import struct
from typing import Any

# descriptor.proto: FieldDescriptorProto.type
DOUBLE, FLOAT, INT64, UINT64, INT32, FIXED64, FIXED32, BOOL, STRING = 1, 2, 3, 4, 5, 6, 7, 8, 9
MESSAGE, BYTES, UINT32, ENUM, SFIXED32, SFIXED64, SINT32, SINT64 = 11, 12, 13, 14, 15, 16, 17, 18
LABEL_REPEATED = 3


def _varint(b: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        c = b[i]
        i += 1
        out |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return out, i


def fields(b: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, raw value) of every field of one message."""
    out, i = [], 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wt = key >> 3, key & 7
        if wt == 0:
            v, i = _varint(b, i)
        elif wt == 1:
            v, i = b[i:i + 8], i + 8
        elif wt == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wt == 5:
            v, i = b[i:i + 4], i + 4
        else:
            raise ValueError(f"wire type {wt} at byte {i}")
        out.append((num, wt, v))
    return out


def _str(v: bytes) -> str:
    return v.decode("utf-8")


class Schema:
    """Message types of a FileDescriptorSet, by full name (``foxglove.SceneUpdate``)."""

    def __init__(self, descriptor_set: bytes) -> None:
        self.types: dict[str, dict[int, tuple[str, int, int, str]]] = {}
        for num, _, f in fields(descriptor_set):
            if num == 1:  # FileDescriptorSet.file
                pkg = next((_str(v) for n, _, v in fields(f) if n == 2), "")
                for n, _, msg in fields(f):
                    if n == 4:  # FileDescriptorProto.message_type
                        self._message(pkg, msg)

    def _message(self, scope: str, d: bytes) -> None:
        name = next(_str(v) for n, _, v in fields(d) if n == 1)
        full = f"{scope}.{name}" if scope else name
        fs: dict[int, tuple[str, int, int, str]] = {}
        for n, _, v in fields(d):
            if n == 2:  # DescriptorProto.field
                fd = {k: x for k, _, x in fields(v)}
                fs[fd[3]] = (_str(fd[1]), fd.get(4, 1), fd.get(5, 0),
                             _str(fd.get(6, b"")).lstrip("."))
            elif n == 3:  # nested_type
                self._message(full, v)
        self.types[full] = fs

    def decode(self, type_name: str, b: bytes) -> dict[str, Any]:
        """Fields by name; repeated fields are lists, absent ones missing."""
        spec = self.types[type_name]
        out: dict[str, Any] = {}
        for num, wt, raw in fields(b):
            if num not in spec:
                continue
            name, label, typ, sub = spec[num]
            if wt == 2 and typ not in (STRING, BYTES, MESSAGE):  # packed scalars
                vals = self._packed(typ, raw)
            else:
                vals = [self._scalar(typ, sub, raw)]
            if label == LABEL_REPEATED:
                out.setdefault(name, []).extend(vals)
            else:
                out[name] = vals[-1]
        return out

    def _scalar(self, typ: int, sub: str, raw: Any) -> Any:
        if typ == MESSAGE:
            return self.decode(sub, raw)
        if typ == STRING:
            return _str(raw)
        if typ == BYTES:
            return bytes(raw)
        if typ == DOUBLE:
            return struct.unpack("<d", raw)[0]
        if typ == FLOAT:
            return struct.unpack("<f", raw)[0]
        if typ in (FIXED64, SFIXED64):
            return struct.unpack("<q" if typ == SFIXED64 else "<Q", raw)[0]
        if typ in (FIXED32, SFIXED32):
            return struct.unpack("<i" if typ == SFIXED32 else "<I", raw)[0]
        if typ == BOOL:
            return bool(raw)
        if typ in (SINT32, SINT64):
            return (raw >> 1) ^ -(raw & 1)
        if typ in (INT32, INT64) and raw >= 1 << 63:
            return raw - (1 << 64)
        return raw

    def _packed(self, typ: int, raw: bytes) -> list[Any]:
        if typ in (DOUBLE, FIXED64, SFIXED64):
            return [self._scalar(typ, "", raw[k:k + 8]) for k in range(0, len(raw), 8)]
        if typ in (FLOAT, FIXED32, SFIXED32):
            return [self._scalar(typ, "", raw[k:k + 4]) for k in range(0, len(raw), 4)]
        out, i = [], 0
        while i < len(raw):
            v, i = _varint(raw, i)
            out.append(self._scalar(typ, "", v))
        return out
