"""Just enough of the protobuf wire format to decode (and, for tests, encode) ``tf.train.Example``.

Example{features=1: Features{feature=1: map<string, Feature>}};
Feature{bytes_list=1 | float_list=2 | int64_list=3}, each a list with ``value = 1``, numbers
packed or not.
"""

from __future__ import annotations

import struct

import numpy as np


class DecodeError(ValueError):
    pass


def read_varint(buf: bytes, pos: int) -> tuple[int, int]:
    """The unsigned LEB128 varint at ``pos`` and the position after it (protobuf's, Thrift compact's)."""
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise DecodeError("truncated varint")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise DecodeError("varint too long")


def fields(buf: bytes):
    """(field number, wire type, value) of each field: ints for varints, bytes for the rest."""
    pos, n = 0, len(buf)
    while pos < n:
        key, pos = read_varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = read_varint(buf, pos)
        elif wire == 2:
            length, pos = read_varint(buf, pos)
            if pos + length > n:
                raise DecodeError("truncated length-delimited field")
            value = buf[pos : pos + length]
            pos += length
        elif wire == 5:
            value = buf[pos : pos + 4]
            pos += 4
        elif wire == 1:
            value = buf[pos : pos + 8]
            pos += 8
        else:
            raise DecodeError(f"unsupported wire type {wire}")
        yield number, wire, value


def _signed(v: int) -> int:
    return v - (1 << 64) if v >= 1 << 63 else v


def _feature(buf: bytes):
    for number, _wire, value in fields(buf):
        if number == 1:
            return [v for n, _w, v in fields(value) if n == 1]
        if number == 2:
            parts = []
            for n, _w, v in fields(value):
                if n == 1:
                    parts.append(np.frombuffer(v, dtype="<f4"))
            return np.concatenate(parts) if parts else np.zeros(0, dtype=np.float32)
        if number == 3:
            out: list[int] = []
            for n, w, v in fields(value):
                if n != 1:
                    continue
                if w == 2:
                    pos = 0
                    while pos < len(v):
                        x, pos = read_varint(v, pos)
                        out.append(_signed(x))
                else:
                    out.append(_signed(v))
            return np.asarray(out, dtype=np.int64)
    return []


def parse_example(buf: bytes) -> dict:
    """A serialised tf.train.Example as {name: list of bytes | float32 array | int64 array}."""
    out = {}
    for number, _w, features in fields(buf):
        if number != 1:
            continue
        for n, _w2, entry in fields(features):
            if n != 1:
                continue
            key, value = None, b""
            for m, _w3, v in fields(entry):
                if m == 1:
                    key = v.decode("utf-8")
                elif m == 2:
                    value = v
            if key is not None:
                out[key] = _feature(value)
    return out


def _key(number: int, wire: int) -> bytes:
    return varint((number << 3) | wire)


def varint(v: int) -> bytes:
    """``v`` as an unsigned LEB128 varint (a negative one as its 64-bit two's complement)."""
    v &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        if v:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def _ld(number: int, payload: bytes) -> bytes:
    return _key(number, 2) + varint(len(payload)) + payload


def encode_example(features: dict) -> bytes:
    """Encode {name: list of bytes | float array | int array} as a tf.train.Example."""
    entries = b""
    for name in sorted(features):
        value = features[name]
        if isinstance(value, (list, tuple)) and (not value or isinstance(value[0], bytes)):
            feature = _ld(1, b"".join(_ld(1, v) for v in value))
        else:
            arr = np.asarray(value)
            if arr.dtype.kind == "f":
                feature = _ld(2, _ld(1, arr.astype("<f4").tobytes()))
            else:
                feature = _ld(3, _ld(1, b"".join(varint(int(x)) for x in arr.ravel())))
        entries += _ld(1, _ld(1, name.encode("utf-8")) + _ld(2, feature))
    return _ld(1, entries)


__all__ = ["parse_example", "encode_example", "DecodeError", "struct"]
