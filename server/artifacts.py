"""HTTP headers for result files; the files themselves are written by
:mod:`cpi_cl.volumes.results`."""

from __future__ import annotations

import base64


def digest_header(hex_digest: str) -> str:
    """``Repr-Digest`` value (RFC 9530) for a sha256 hex digest."""
    return "sha-256=:" + base64.b64encode(bytes.fromhex(hex_digest)).decode() + ":"
