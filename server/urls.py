"""The service's own absolute URL, for links and ``Location``: never taken from ``Host``.

In order: ``--public-url``; ``X-Forwarded-Proto`` / ``X-Forwarded-Host`` when the peer is one of
``--trusted-proxy``; else the local address the connection arrived on (the socket's, which a
client cannot choose by a header).
"""

from __future__ import annotations

import re

from fastapi import Request

_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+)(:[0-9]{1,5})?$")


def _authority(host: str, port: int | None, scheme: str) -> str:
    with_brackets = f"[{host}]" if ":" in host and not host.startswith("[") else host
    default = {"http": 80, "https": 443}.get(scheme)
    return with_brackets if port is None or port == default else f"{with_brackets}:{port}"


def _forwarded(request: Request) -> str | None:
    """``scheme://host`` from a trusted proxy's X-Forwarded-* headers, or None."""
    trusted = {t.strip() for t in request.app.state.settings.trusted_proxies.split(",")
               if t.strip()}
    peer = request.client.host if request.client else None
    if not trusted or peer is None or peer not in trusted:
        return None
    proto = request.headers.get("x-forwarded-proto", "").split(",")[0].strip().lower()
    host = request.headers.get("x-forwarded-host", "").split(",")[0].strip()
    if proto not in ("http", "https") or not _HOST.match(host):
        return None
    return f"{proto}://{host}"


def base_url(request: Request) -> str:
    """The absolute URL of the service root, without a trailing slash."""
    settings = request.app.state.settings
    if settings.public_url:
        return settings.public_url.rstrip("/")
    forwarded = _forwarded(request)
    if forwarded:
        return forwarded
    scheme = "https" if request.scope.get("scheme") == "https" else "http"
    server = request.scope.get("server")
    if server and server[0]:
        host, port = server[0], server[1]
    else:  # a Unix socket: the bind address
        host, port = settings.host, settings.port
    return f"{scheme}://{_authority(host, port, scheme)}"


def check_public_url(url: str) -> str:
    """``url`` if it is an absolute http(s) URL without query or fragment; else ValueError."""
    m = re.match(r"^(https?)://([^/?#]+)(/[^?#]*)?$", url)
    if not m or not _HOST.match(m.group(2)):
        raise ValueError(f"--public-url must be http(s)://HOST[:PORT][/PATH], got {url!r}")
    return url.rstrip("/")
