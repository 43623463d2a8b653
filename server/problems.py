"""RFC 9457 problem details: one exception type, rendered as ``application/problem+json``."""

from __future__ import annotations

import os
from http import HTTPStatus

from fastapi.responses import JSONResponse

PROBLEM_TYPE = "https://cpi-cl.invalid/problems/"
OGC = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/"
MEDIA_TYPE = "application/problem+json"


class Problem(Exception):
    """An error answered to the client. ``kind`` names the problem type (a URI suffix)."""

    def __init__(self, status: int, kind: str, detail: str, *, title: str | None = None,
                 headers: dict[str, str] | None = None, ogc: bool = False, **extra) -> None:
        super().__init__(detail)
        self.status = status
        self.kind = kind
        self.detail = detail
        self.title = title or _title(status)
        self.headers = headers or {}
        self.type = (OGC if ogc else PROBLEM_TYPE) + kind
        self.extra = extra

    def body(self, instance: str | None = None) -> dict:
        d = {"type": self.type, "title": self.title, "status": self.status,
             "detail": redact(self.detail)}
        if instance:
            d["instance"] = instance
        d.update({k: redact(v) if isinstance(v, str) else v for k, v in self.extra.items()})
        return d

    def response(self, instance: str | None = None,
                 extra_headers: dict[str, str] | None = None) -> JSONResponse:
        headers = {**self.headers, **(extra_headers or {})}
        return JSONResponse(self.body(instance), status_code=self.status, headers=headers,
                            media_type=MEDIA_TYPE)


#: (absolute server folder, what a client is shown instead), longest first
_HIDDEN: list[tuple[str, str]] = []


def hide_path(folder: str | os.PathLike, shown_as: str) -> None:
    """Problem details show ``shown_as`` wherever ``folder`` (absolute) appears in them."""
    for variant in {os.fspath(folder), os.path.realpath(folder)}:
        if len(variant) > 1 and (variant, shown_as) not in _HIDDEN:
            _HIDDEN.append((variant, shown_as))
    _HIDDEN.sort(key=lambda h: -len(h[0]))


def redact(text: str) -> str:
    """``text`` with the server's folders hidden (see :func:`hide_path`)."""
    for folder, shown_as in _HIDDEN:
        text = text.replace(folder + os.sep, shown_as + "/").replace(folder, shown_as)
    return text


def _title(status: int) -> str:
    if status == 460:
        return "Checksum Mismatch"
    try:
        return HTTPStatus(status).phrase
    except ValueError:
        return "Error"


def not_found(what: str, ident: str) -> Problem:
    """404 for a missing (or another user's) resource: the two are indistinguishable."""
    if what == "job":
        return Problem(404, "no-such-job", f"no job {ident!r}", ogc=True)
    if what == "process":
        return Problem(404, "no-such-process", f"no process {ident!r}", ogc=True)
    return Problem(404, f"no-such-{what}", f"no {what} {ident!r}")


#: JSON schema of a problem body, for the OpenAPI document.
PROBLEM_SCHEMA = {
    "type": "object",
    "properties": {
        "type": {"type": "string"},
        "title": {"type": "string"},
        "status": {"type": "integer"},
        "detail": {"type": "string"},
        "instance": {"type": "string"},
    },
    "required": ["type", "title", "status"],
}
