"""The studio's binary message: a JSON header followed by typed arrays.

Layout (little-endian), read by ``static/studio.js`` with a DataView::

    uint32  header length H (bytes, a multiple of 4)
    H bytes UTF-8 JSON, padded with spaces: {..., "arrays": {name: {dtype, offset, length}}}
    arrays  each aligned to 4 bytes; offset counts from the end of the header

Float32 positions (``Float32Array``) and Uint32 / Int32 indices are what
WebGL takes directly, so the page builds its buffers without copying.
"""
from __future__ import annotations

import json
import struct

import numpy as np

MEDIA_TYPE = "application/x-caristudy-mesh"
DTYPES = {"float32": np.float32, "uint32": np.uint32, "int32": np.int32}
ALIGN = 4


def encode(header: dict, arrays: dict) -> bytes:
    """One message: ``header`` (JSON-serialisable) and ``arrays`` {name: (array, dtype name)}."""
    blobs, table, offset = [], {}, 0
    for name, (values, dtype) in arrays.items():
        data = np.ascontiguousarray(values, dtype=np.dtype(DTYPES[dtype]).newbyteorder("<")).tobytes()
        table[name] = {"dtype": dtype, "offset": offset, "length": int(np.size(values))}
        blobs.append(data)
        offset += len(data)  # every dtype is 4 bytes wide: blobs stay aligned
    text = json.dumps({**header, "arrays": table}, separators=(",", ":")).encode("utf-8")
    text += b" " * (-len(text) % ALIGN)
    return struct.pack("<I", len(text)) + text + b"".join(blobs)


def decode(message: bytes) -> tuple:
    """Inverse of :func:`encode`: ``(header, {name: numpy array})`` (tests and benchmarks use it)."""
    (size,) = struct.unpack_from("<I", message, 0)
    header = json.loads(message[4:4 + size].decode("utf-8"))
    start = 4 + size
    arrays = {}
    for name, spec in header.get("arrays", {}).items():
        dtype = np.dtype(DTYPES[spec["dtype"]]).newbyteorder("<")
        arrays[name] = np.frombuffer(message, dtype=dtype, count=spec["length"],
                                     offset=start + spec["offset"])
    return header, arrays
