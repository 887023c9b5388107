"""Decoding a ``softforce.Telemetry`` protobuf message (``crates/sfa_core/proto/telemetry.proto``)
into the same dict a JSON ``/telemetry`` message gives, without a protobuf library.

The message is flat proto3: field number = the field's place in the record layout + 1 (the
layout a recording's ``softforce.recording`` metadata holds, in ``FIELDS`` order); integers
are ``int64`` varints, the scalar float (``t_s``) a ``double``, the vector floats packed
``repeated sint32`` fixed-point counts: the value is ``count / per_unit``, with ``per_unit``
per field from the same metadata (``protobuf_fixed_point``, written from sfa_core's table
``record::proto::PROTO_FIELDS``: no resolution is copied here). A vector float left out is NaN
(not measured); the counts ``-2**31``, ``2**31 - 1`` and ``-(2**31 - 1)`` are NaN, +inf and
-inf. The integer fields that the same metadata names (``lateness_ns`` and ``compute_ns``,
carried in whole microseconds: ``0.001`` counts per ns) read as ``round(count / per_unit)``, an
integer in the record's unit again. A scalar left out is 0 (proto3's default); a field number
the layout does not know is skipped (a newer writer's field).

Files whose ``protobuf_fixed_point`` has no integer field (written before the timing fields
were carried in us) carry them in ns, and read as such.

Files whose metadata has no ``protobuf_fixed_point`` (written by the development builds of
one day, before fixed point) carry the vector floats as packed ``repeated float`` (float32),
and read as such."""

from __future__ import annotations

import math
import struct
from typing import Any

from .errors import RecordingError
from .telemetry import dtype_for

_DOUBLE = struct.Struct("<d")
_FLOAT = struct.Struct("<f")


def _varint(data: bytes, i: int) -> tuple[int, int]:
    """The varint at ``data[i:]`` and the index after it."""
    value, shift = 0, 0
    while True:
        byte = data[i]
        i += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, i
        shift += 7


def _int64(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


_NAN_COUNT, _POS_INF_COUNT, _NEG_INF_COUNT = -(1 << 31), (1 << 31) - 1, -((1 << 31) - 1)


def _fixed_values(chunk: bytes, per_unit: float) -> list[float]:
    """Packed sint32 counts (zigzag varints) as values in the record's unit."""
    out, i = [], 0
    while i < len(chunk):
        v, i = _varint(chunk, i)
        count = (v >> 1) ^ -(v & 1)
        if count == _NAN_COUNT:
            out.append(math.nan)
        elif count == _POS_INF_COUNT:
            out.append(math.inf)
        elif count == _NEG_INF_COUNT:
            out.append(-math.inf)
        else:
            out.append(count / per_unit)
    return out


def _packed_varints(chunk: bytes) -> list[int]:
    out, i = [], 0
    while i < len(chunk):
        v, i = _varint(chunk, i)
        out.append(_int64(v))
    return out


class Decoder:
    """Decodes the messages of one recording, given its layout ``fields``: a list of
    ``(name, offset, length, kind)`` as ``softforce.recording``'s ``fields`` holds them, and
    ``fixed_point``: {vector float field: counts per unit}, its ``protobuf_fixed_point``
    (None for a float32 file)."""

    def __init__(
        self, fields: list[tuple[str, int, int, str]], fixed_point: dict[str, float] | None
    ) -> None:
        self.fields = fields
        self.fixed_point = fixed_point
        self.defaults: dict[str, Any] = {}
        dtype = dtype_for(fields)  # which fields are scalars (no axis, even of length 1)
        for name, _offset, length, kind in fields:
            zero = 0 if kind == "int" else 0.0
            if dtype[name].shape == ():
                self.defaults[name] = zero
            elif kind == "float" and fixed_point is not None:
                if name not in fixed_point:
                    raise RecordingError(f"protobuf_fixed_point: no resolution for {name}")
                self.defaults[name] = [math.nan] * length  # left out: not measured
            else:
                self.defaults[name] = [zero] * length

    def decode(self, data: bytes) -> dict[str, Any]:
        """The message ``data`` as {field name: value}: a number for a scalar, a list for a
        vector. Raises ``RecordingError`` for bytes that are not a protobuf message."""
        out = dict(self.defaults)
        try:
            self._fill(bytes(data), out)
        except (IndexError, struct.error, ValueError) as e:
            raise RecordingError(f"a /telemetry message is not softforce.Telemetry ({e})") from None
        return out

    def _fill(self, data: bytes, out: dict[str, Any]) -> None:
        i, end = 0, len(data)
        while i < end:
            key, i = _varint(data, i)
            number, wire = key >> 3, key & 7
            field = self.fields[number - 1] if 0 < number <= len(self.fields) else None
            if wire == 0:
                raw, i = _varint(data, i)
                value: Any = _int64(raw)
                if field is not None and self.fixed_point and field[0] in self.fixed_point:
                    value = round(value / self.fixed_point[field[0]])
            elif wire == 1:
                value = _DOUBLE.unpack_from(data, i)[0]
                i += 8
            elif wire == 5:
                value = _FLOAT.unpack_from(data, i)[0]
                i += 4
            elif wire == 2:
                length, i = _varint(data, i)
                chunk = data[i : i + length]
                if len(chunk) != length:
                    raise ValueError("a length-delimited field runs past the message")
                i += length
                if field is None:
                    continue
                if field[3] == "int":
                    value = _packed_varints(chunk)
                elif self.fixed_point is not None:
                    value = _fixed_values(chunk, self.fixed_point[field[0]])
                else:
                    value = list(struct.unpack(f"<{length // 4}f", chunk))
            else:
                raise ValueError(f"wire type {wire} is not one softforce.Telemetry uses")
            if field is not None:
                out[field[0]] = value
