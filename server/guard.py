"""The outermost ASGI layer: a request id, security headers, and limits on every request body.

A body is counted as it arrives, whether it declares ``Content-Length`` or comes chunked: past
``max_json_bytes`` (a tus PATCH: past ``max_upload_bytes``; tus checks the upload's remaining
length itself) the request is answered 413. A body must also keep coming: no wait longer than
``request_timeout`` seconds for the next chunk, and once ``body_timeout`` seconds have passed, an
average of at least ``min_body_rate`` bytes/s since the head arrived, or it is answered 408. Either
answer closes the connection; the application sees the client disconnect and its own answer is
dropped. A stalled tus PATCH is the exception: the upload keeps the bytes that did arrive, so the
guard lets it commit them and answer the 408 itself with the committed ``Upload-Offset``
(:func:`body_stalled` tells it why its body ended); that answer closes the connection too.

A request that declares both ``Content-Length`` and ``Transfer-Encoding`` is answered 400 (413
when the length it declares is over the limit) and the connection closed before anything reads
its body (RFC 9112 section 6.1): the two framings disagree about where the next request starts,
which is how requests are smuggled past a proxy.
"""

from __future__ import annotations

import asyncio
import logging
import time
import uuid
from collections.abc import Awaitable, Callable
from typing import Any

from . import logs
from .config import Settings
from .problems import Problem
from .protocols import TUS_VERSION

log = logs.get("http")

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

#: The page's own scripts, styles and images (results arrive as blob: URLs); nothing framed.
PAGE_CSP = ("default-src 'self'; img-src 'self' blob: data:; object-src 'none'; "
            "base-uri 'none'; form-action 'self'; frame-ancestors 'none'")
#: Swagger UI at /docs loads its script and style from a CDN and starts with an inline script.
DOCS_PREFIXES = ("/docs",)
SECURITY_HEADERS = (
    (b"x-content-type-options", b"nosniff"),
    (b"x-frame-options", b"DENY"),
    (b"referrer-policy", b"no-referrer"),
)


def _header(scope: Scope, name: bytes) -> bytes | None:
    for k, v in scope.get("headers", ()):
        if k == name:
            return v
    return None


def is_tus_patch(scope: Scope) -> bool:
    """A tus PATCH carries file bytes: the only request whose body may be large."""
    return scope.get("method") == "PATCH" and scope.get("path", "").startswith("/uploads/")


#: the key in the request's state under which the guard leaves why it cut a tus PATCH's body
STALLED = "body_stalled"


def body_stalled(scope: Scope) -> str | None:
    """Why the guard cut this request's body for being too slow (a sentence), or None: the
    disconnect the application saw was the guard's, and the client waits for an answer."""
    return scope.get("state", {}).get(STALLED)


class Guard:
    """ASGI middleware around the whole application (Starlette's error handler included).

    ``on_answer(method, status)`` is called for every request this layer answers itself."""

    def __init__(self, app: ASGIApp, settings: Settings,
                 on_answer: Callable[[str, int], None] | None = None) -> None:
        self.app = app
        self.settings = settings
        self.on_answer = on_answer

    def limit(self, scope: Scope) -> int:
        """Bytes the body of this request may have."""
        s = self.settings
        return s.max_upload_bytes if is_tus_patch(scope) else s.max_json_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        rid = (_header(scope, b"x-request-id") or b"").decode("latin-1")[:64] \
            or uuid.uuid4().hex[:16]
        scope.setdefault("state", {})["request_id"] = rid
        path = scope.get("path", "")
        extra = [(b"x-request-id", rid.encode("latin-1"))]
        extra += SECURITY_HEADERS
        if not path.startswith(DOCS_PREFIXES):
            extra.append((b"content-security-policy", PAGE_CSP.encode()))
        body = _Body(self, scope, receive, send, extra)
        declared = _header(scope, b"content-length")
        limit = self.limit(scope)
        if declared is not None and declared.isdigit() and int(declared) > limit:
            await body.answer(body.too_large(limit))  # closes too, whatever the framing
            return
        if declared is not None and _header(scope, b"transfer-encoding") is not None:
            await body.answer(Problem(
                400, "ambiguous-framing", "a request may declare Content-Length or "
                "Transfer-Encoding, not both; the connection is closed"))
            return
        try:
            await self.app(scope, body.receive, body.send)
        except Exception:
            if not (body.answered or body.cut is not None):
                raise
            # the application failed on the body this layer cut off
            log.debug("after a guard answer", exc_info=True, extra={"request_id": rid})
        if body.cut is not None and not body.started:
            await body.answer(body.cut)  # the application left the stalled request unanswered


class _Body:
    """The state of one request's body: bytes seen, deadlines, whether this layer answered."""

    def __init__(self, guard: Guard, scope: Scope, receive: Receive, send: Send,
                 extra: list[tuple[bytes, bytes]]) -> None:
        self.guard = guard
        self.scope = scope
        self._receive = receive
        self._send = send
        self.extra = extra
        self.t0 = time.monotonic()
        self.received = 0
        self.complete = False
        self.started = False
        self.answered = False
        #: the 408 of a tus PATCH whose body this layer cut, left to the application to answer
        self.cut: Problem | None = None

    # -- what the application sees ----------------------------------------------------------
    async def send(self, message: Message) -> None:
        if self.answered:
            return  # this layer already answered: the application's answer is dropped
        if message["type"] == "http.response.start":
            self.started = True
            present = {k.lower() for k, _ in message.get("headers", ())}
            extra = list(self.extra)
            if self.cut is not None:  # the rest of the body is never read: close after
                extra.append((b"connection", b"close"))
            message = {**message, "headers": [*message.get("headers", ()),
                                              *(h for h in extra if h[0] not in present)]}
        await self._send(message)

    async def receive(self) -> Message:
        if self.answered or self.cut is not None:
            return {"type": "http.disconnect"}
        if self.complete:  # e.g. waiting for a disconnect while streaming a response
            return await self._receive()
        s = self.guard.settings
        elapsed = time.monotonic() - self.t0
        # the body falls behind min_body_rate at max(body_timeout, received / rate) seconds
        behind = max(s.body_timeout, self.received / s.min_body_rate) if s.min_body_rate > 0 \
            else float("inf")
        wait = max(0.0, min(s.request_timeout, behind - elapsed))
        try:
            message = await asyncio.wait_for(self._receive(), wait)
        except TimeoutError:
            problem = self.too_slow()
            if is_tus_patch(self.scope):
                # answering now would race the upload's commit of the bytes that did arrive:
                # the client would read an offset that is about to move
                self.cut = problem
                self.scope["state"][STALLED] = problem.detail
                self.refused(problem)
            else:
                await self.answer(problem)
            return {"type": "http.disconnect"}
        if message["type"] == "http.request":
            self.received += len(message.get("body", b""))
            limit = self.guard.limit(self.scope)
            if self.received > limit:
                await self.answer(self.too_large(limit))
                return {"type": "http.disconnect"}
            if not message.get("more_body", False):
                self.complete = True
        return message

    # -- this layer's own answers -----------------------------------------------------------
    def too_large(self, limit: int) -> Problem:
        where = " (uploads go through /uploads)" if not is_tus_patch(self.scope) else ""
        return Problem(413, "body-too-large",
                       f"request bodies are limited to {limit} bytes{where}", max_bytes=limit)

    def too_slow(self) -> Problem:
        s = self.guard.settings
        return Problem(408, "request-timeout",
                       f"the request body stalled: after {self.received} bytes in "
                       f"{time.monotonic() - self.t0:.1f} s (no chunk may take longer than "
                       f"{s.request_timeout:g} s, and after {s.body_timeout:g} s a body must "
                       f"average {s.min_body_rate:g} bytes/s)")

    async def answer(self, problem: Problem) -> None:
        """Answer ``problem`` and close the connection (its body was not read to the end)."""
        if self.answered or self.started:
            self.answered = True  # too late for a status; the disconnect still stops the app
            return
        headers = {"Connection": "close"}
        path = self.scope.get("path", "")
        if path.startswith("/uploads"):
            headers["Tus-Resumable"] = TUS_VERSION
        response = problem.response(path, headers)
        await response({**self.scope}, self._receive, self.send)
        self.answered = True
        if problem is not self.cut:  # a cut body was logged when it was cut
            self.refused(problem)
        if self.guard.on_answer is not None:
            self.guard.on_answer(self.scope.get("method", ""), problem.status)

    def refused(self, problem: Problem) -> None:
        """Log that this layer refused the request."""
        log.log(logging.WARNING, "request refused", extra={
            "request_id": self.scope["state"]["request_id"], "method": self.scope.get("method"),
            "path": self.scope.get("path", ""), "status": problem.status,
            "bytes": self.received})
