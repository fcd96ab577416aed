"""The openpi wire format: msgpack with NumPy arrays.

A NumPy array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": shape}``; a NumPy scalar as ``{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}``.
This is the layout of ``openpi_client.msgpack_numpy`` (openpi-client 0.1.2), re-implemented here so
that the server does not depend on the client package, and hardened: a decoded array is checked
(dtype kind, byte count against the shape) instead of trusting the peer.

  pack(obj) -> bytes                     nested dicts/lists of numbers, strings, arrays
  unpack(data: bytes) -> obj             raises :class:`WireError` naming what is wrong
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

# dtype kinds accepted on the wire: bool, signed/unsigned int, float. Object, void and complex are refused
# (object arrays could not be rebuilt from a buffer safely, and none of our fields is complex).
_WIRE_KINDS = ("b", "i", "u", "f")


class WireError(ValueError):
    """A message that is not valid msgpack-numpy."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _WIRE_KINDS:
            raise WireError(f"cannot send array of dtype {obj.dtype} (kinds allowed: {_WIRE_KINDS})")
        return {
            b"__ndarray__": True,
            b"data": np.ascontiguousarray(obj).tobytes(),
            b"dtype": obj.dtype.str,
            b"shape": list(obj.shape),
        }
    if isinstance(obj, np.generic):
        if obj.dtype.kind not in _WIRE_KINDS:
            raise WireError(f"cannot send scalar of dtype {obj.dtype}")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot serialize object of type {type(obj).__name__}")


def _decode(obj: dict) -> Any:
    if b"__ndarray__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
            shape = tuple(int(s) for s in obj[b"shape"])
            data = obj[b"data"]
        except (KeyError, TypeError, ValueError) as e:
            raise WireError(f"malformed ndarray record: {e!r}") from None
        if dtype.kind not in _WIRE_KINDS:
            raise WireError(f"ndarray dtype {dtype} not accepted (kinds allowed: {_WIRE_KINDS})")
        if any(s < 0 for s in shape):
            raise WireError(f"ndarray shape {shape} has a negative dimension")
        if not isinstance(data, (bytes, bytearray)):
            raise WireError(f"ndarray data must be bytes, got {type(data).__name__}")
        want = math.prod(shape) * dtype.itemsize
        if len(data) != want:
            raise WireError(
                f"ndarray of shape {shape} and dtype {dtype} needs {want} bytes, got {len(data)}"
            )
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        try:
            dtype = np.dtype(obj[b"dtype"])
        except (KeyError, TypeError) as e:
            raise WireError(f"malformed numpy scalar record: {e!r}") from None
        if dtype.kind not in _WIRE_KINDS:
            raise WireError(f"numpy scalar dtype {dtype} not accepted")
        return dtype.type(obj.get(b"data"))
    return obj


def pack(obj: Any) -> bytes:
    """Serialize ``obj`` (dicts, lists, str, numbers, NumPy arrays/scalars) to msgpack bytes."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decode msgpack-numpy bytes; arrays come back read-only. Raises :class:`WireError`."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected a binary frame, got {type(data).__name__}")
    try:
        return msgpack.unpackb(bytes(data), object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as e:  # msgpack raises several unrelated exception types
        raise WireError(f"message is not valid msgpack: {type(e).__name__}: {e}") from None
