"""msgpack with numpy arrays, in the wire format of openpi-client's ``msgpack_numpy``.

An array travels as the map ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": [dims]}`` (C order) and a numpy scalar as ``{b"__npgeneric__": True, b"data": value,
b"dtype": dtype.str}``, with bytes keys, exactly as openpi-client 0.1.2 packs them; everything
else is plain msgpack (str keys and values stay str). Object, void and complex dtypes are
refused, as there, so nothing ever needs pickle.

This module needs only numpy and msgpack (no JAX), so that clients in other environments can
use it; openpi-client itself cannot be a dependency (it pins numpy < 2).

    data = wire.packb({"state": np.zeros(8, np.float32)})
    obs = wire.unpackb(data)        # arrays are read-only views of the message bytes
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = ("V", "O", "c")


def _pack_default(obj: Any) -> Any:
  if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
    raise ValueError(f"wire: unsupported dtype {obj.dtype} (object, void and complex arrays are refused)")
  if isinstance(obj, np.ndarray):
    return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
  if isinstance(obj, np.generic):
    return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
  raise TypeError(f"wire: cannot pack an object of type {type(obj).__name__}")


def _unpack_hook(obj: dict) -> Any:
  if b"__ndarray__" in obj:
    return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=tuple(obj[b"shape"]))
  if b"__npgeneric__" in obj:
    return np.dtype(obj[b"dtype"]).type(obj[b"data"])
  return obj


def packb(obj: Any) -> bytes:
  """msgpack bytes of ``obj`` (dicts, lists, str, numbers, bools, None, numpy arrays and scalars)."""
  return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
  """The object of ``packb`` / openpi-client's ``msgpack_numpy.packb``; arrays are read-only."""
  return msgpack.unpackb(data, object_hook=_unpack_hook)
