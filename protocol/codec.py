"""msgpack codec with numpy arrays.

Every message is a msgpack map ``{"v": SCHEMA_VERSION, "type": <name>, ...fields}``; a numpy
array travels as the map ``{"__nd__": True, "dtype": str, "shape": [..], "bytes": bin}``.
Decoding never raises anything but ``ProtocolError``.
"""

from __future__ import annotations

import msgpack
import numpy as np

from protocol.errors import ProtocolError

_ALLOWED_DTYPES = {"uint8", "int8", "uint16", "int16", "int32", "uint32", "int64", "float16", "float32", "float64", "bool"}
_MAX_DEPTH = 32


def _default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.name not in _ALLOWED_DTYPES:
            raise TypeError(f"array dtype {obj.dtype} cannot be sent")
        return {"__nd__": True, "dtype": obj.dtype.name, "shape": list(obj.shape), "bytes": np.ascontiguousarray(obj).tobytes()}
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def pack(obj) -> bytes:
    """msgpack-encode plain values, dicts, lists, bytes and numpy arrays."""
    return msgpack.packb(obj, default=_default, use_bin_type=True)


def _decode_array(d: dict) -> np.ndarray:
    dtype, shape, buf = d.get("dtype"), d.get("shape"), d.get("bytes")
    if not isinstance(dtype, str) or dtype not in _ALLOWED_DTYPES:
        raise ProtocolError(f"array has unsupported dtype {dtype!r}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape) or len(shape) > 8:
        raise ProtocolError(f"array has a bad shape {shape!r}")
    if not isinstance(buf, bytes):
        raise ProtocolError("array bytes are missing")
    dt = np.dtype(dtype)
    count = int(np.prod(shape, dtype=np.int64)) if shape else 1
    if count * dt.itemsize != len(buf):
        raise ProtocolError(f"array of shape {shape} and dtype {dtype} needs {count * dt.itemsize} bytes, got {len(buf)}")
    return np.frombuffer(buf, dtype=dt).reshape(shape)


def _walk(obj, depth: int = 0):
    if depth > _MAX_DEPTH:
        raise ProtocolError("message nests too deeply")
    if isinstance(obj, dict):
        if obj.get("__nd__") is True:
            return _decode_array(obj)
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise ProtocolError(f"map key {k!r} is not a string")
            out[k] = _walk(v, depth + 1)
        return out
    if isinstance(obj, list):
        return [_walk(v, depth + 1) for v in obj]
    return obj


def unpack(payload: bytes, max_bytes: int) -> object:
    """Decode msgpack bytes (at most ``max_bytes``) into plain values and numpy arrays."""
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"payload must be bytes, got {type(payload).__name__}")
    if len(payload) > max_bytes:
        raise ProtocolError(f"message of {len(payload)} bytes exceeds the limit of {max_bytes} bytes")
    if len(payload) == 0:
        raise ProtocolError("empty message")
    try:
        raw = msgpack.unpackb(bytes(payload), raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError, ...)
        raise ProtocolError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    try:
        return _walk(raw)
    except (TypeError, ValueError, OverflowError, MemoryError) as exc:  # a structure no check foresaw
        if isinstance(exc, ProtocolError):
            raise
        raise ProtocolError(f"malformed message structure: {type(exc).__name__}: {exc}") from None
