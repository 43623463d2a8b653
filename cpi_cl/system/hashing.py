"""SHA-256 digests: of a file's bytes and of an array's float32 C-order bytes.

The one place for content hashes (dataset identity, upload checksums, result digests), so that
every layer computes the same digest the same way.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np

BLOCK_BYTES = 1 << 20
ARRAY_PIECE = 1 << 24  # float32 elements per hashed piece (64 MiB)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(BLOCK_BYTES), b""):
            h.update(block)
    return h.hexdigest()


def sha256_bytes(data: bytes | memoryview) -> str:
    """Hex SHA-256 of a byte string."""
    return hashlib.sha256(data).hexdigest()


def array_sha256(values: np.ndarray, release=None) -> str:
    """Hex SHA-256 of an array's float32 bytes in C order, hashed in 64 MiB pieces;
    ``release(piece)`` is called after each piece (to drop file-mapped pages)."""
    h = hashlib.sha256()
    flat = np.ascontiguousarray(values, dtype=np.float32).reshape(-1)
    for i in range(0, flat.size, ARRAY_PIECE):
        piece = flat[i : i + ARRAY_PIECE]
        h.update(piece)
        if release is not None:
            release(piece)
    return h.hexdigest()
