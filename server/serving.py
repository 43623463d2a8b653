"""Run the application on uvicorn so that slow or idle clients cannot hold the server.

- **Header deadline.** A connection must deliver a whole request head within ``header_timeout``
  seconds of opening (or of the first byte of its next request); else it is closed. uvicorn has
  no such deadline of its own.
- **Connection cap.** At most ``max_connections`` sockets are open at once (plus one accept
  burst, :func:`accept_burst`), well below the process's file-descriptor limit (raised to its
  hard limit at start), so that ``accept()`` never fails with "Too many open files". A new
  connection past the cap closes the one that has waited longest for a request head (idle
  keep-alive or a slow head); when every one of them is busy with a request, the new one is
  answered 503 and closed.
- **Problem documents from the parser.** A request that h11 cannot parse (a malformed request
  line or header, a missing or repeated ``Host``, a bad or conflicting ``Content-Length``, a
  ``Transfer-Encoding`` other than ``chunked``, a head too large, broken chunked framing in a
  body the application is reading) is answered as an RFC 9457 problem document, not uvicorn's
  plain-text 400, with status 400 (431 for a head too large), and the connection closed.
- uvicorn's ``limit_concurrency`` (503 when that many requests are in flight) and
  ``timeout_keep_alive``; the body deadlines are :mod:`cpi_cl.server.guard`'s.
"""

from __future__ import annotations

import asyncio
import json
import resource
import sys
from http import HTTPStatus

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from . import logs
from .config import Settings
from .guard import PAGE_CSP, SECURITY_HEADERS
from .problems import MEDIA_TYPE, Problem

log = logs.get("http")

#: descriptors kept for everything but client sockets: the store (3 per thread of the
#: thread pool), files being uploaded or served, worker pipes, logs
RESERVED_FDS = 192
MAX_FDS = 1 << 20
_BUSY = (b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nContent-Length: 0\r\n"
         b"Retry-After: 1\r\n\r\n")
#: the statuses of h11's suggestions that are kept; its 501 (a transfer coding other than
#: chunked) is the client's fault and answered 400, as every other refusal of client input
PARSER_STATUSES = (400, 431)
#: characters of h11's reason kept in the problem's detail (it may quote the client's bytes)
REASON_CHARS = 200


def parser_problem(error: BaseException | None) -> Problem:
    """The problem document for a request h11 refused with ``error``."""
    status = getattr(error, "error_status_hint", 400)
    if status not in PARSER_STATUSES:
        status = 400
    reason = str(error or "")[:REASON_CHARS] or "malformed request"
    return Problem(status, "malformed-request", f"the request is not valid HTTP/1.1 ({reason}); "
                   "the connection is closed")


def raise_nofile() -> int:
    """Raise the soft RLIMIT_NOFILE to the hard limit (bounded); returns the soft limit."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = MAX_FDS if hard == resource.RLIM_INFINITY else min(hard, MAX_FDS)
    if soft == resource.RLIM_INFINITY or soft >= target:
        return MAX_FDS if soft == resource.RLIM_INFINITY else soft
    try:
        resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
    except (ValueError, OSError):
        return soft
    return target


def connection_cap(nofile: int, requested: int | None) -> int:
    """Client sockets allowed under a descriptor limit of ``nofile``: half of what is left after
    :data:`RESERVED_FDS` (each request may open a file too), at least 8; ``requested`` when
    given, but never more than that."""
    auto = max(8, (nofile - RESERVED_FDS) // 2)
    return auto if requested is None else max(1, min(requested, auto))


def accept_burst(cap: int) -> int:
    """The listen backlog, which is also how many sockets asyncio accepts at once: small
    enough that a burst of them fits beside ``cap`` open ones under the descriptor limit."""
    return max(8, min(2048, cap // 2))


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol with a header deadline and the connection cap (class attributes,
    set by :func:`protocol_for`)."""

    header_timeout: float = 10.0
    max_connections: int = 1000
    #: connections waiting for a request head, longest waiting first (a dict keeps order)
    waiting: dict[GuardedH11Protocol, None] = {}

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        self._head_timer: asyncio.TimerHandle | None = None
        super().connection_made(transport)
        self._arm_head_timer()
        if len(self.connections) > self.max_connections:
            self._shed()
        if not self.transport.is_closing():
            self.waiting[self] = None

    def _shed(self) -> None:
        victim = next(iter(self.waiting), None)
        if victim is not None:
            self.waiting.pop(victim, None)
            victim.transport.close()
            log.warning("connection cap: closed the connection idle the longest",
                        extra={"open": len(self.connections), "cap": self.max_connections})
        else:
            self.transport.write(_BUSY)
            self.transport.close()
            log.warning("connection cap: every connection is busy; answered 503",
                        extra={"open": len(self.connections), "cap": self.max_connections})

    def _arm_head_timer(self) -> None:
        if self._head_timer is None:
            self._head_timer = self.loop.call_later(self.header_timeout, self._head_expired)

    def _disarm_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_expired(self) -> None:
        self._head_timer = None
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            log.info("request head not received in time; connection closed",
                     extra={"seconds": self.header_timeout})
            self.waiting.pop(self, None)
            self.transport.close()

    def data_received(self, data: bytes) -> None:
        if self.conn.their_state is h11.IDLE:
            self._arm_head_timer()  # the first byte of a (next) request head
        super().data_received(data)
        if self.conn.their_state is not h11.IDLE:
            self._disarm_head_timer()
            self.waiting.pop(self, None)

    def on_response_complete(self) -> None:
        super().on_response_complete()
        if self.conn.their_state is h11.IDLE and not self.transport.is_closing():
            self.waiting.pop(self, None)
            self.waiting[self] = None  # idle again: last in line to be shed

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm_head_timer()
        self.waiting.pop(self, None)
        super().connection_lost(exc)

    def send_400_response(self, msg: str) -> None:
        """Answer a request h11 refused with a problem document (:func:`parser_problem`) and
        close. uvicorn calls this inside its ``except h11.RemoteProtocolError`` block, so
        ``sys.exception()`` is h11's error, with its reason and suggested status."""
        problem = parser_problem(sys.exception())
        self._disarm_head_timer()
        self.waiting.pop(self, None)
        if self.conn.our_state not in (h11.IDLE, h11.SEND_RESPONSE):
            # the application's answer has begun: a second one cannot follow it
            self.transport.close()
            return
        body = json.dumps(problem.body()).encode()
        headers = [(b"content-type", MEDIA_TYPE.encode()),
                   (b"content-length", str(len(body)).encode()),
                   (b"connection", b"close"), *SECURITY_HEADERS,
                   (b"content-security-policy", PAGE_CSP.encode())]
        rid = self._request_id()
        if rid:
            headers.append((b"x-request-id", rid.encode("latin-1")))
        try:
            reason = HTTPStatus(problem.status).phrase.encode()
            out = [self.conn.send(h11.Response(status_code=problem.status, headers=headers,
                                               reason=reason)),
                   self.conn.send(h11.Data(data=body)), self.conn.send(h11.EndOfMessage())]
            self.transport.write(b"".join(x for x in out if x))
        except h11.LocalProtocolError:
            log.debug("no answer possible to a malformed request", exc_info=True)
        log.info("malformed request refused", extra={"status": problem.status,
                                                      "detail": problem.detail})
        self.transport.close()

    def _request_id(self) -> str:
        """The id the guard gave the request whose body broke (empty for a broken head)."""
        cycle = getattr(self, "cycle", None)
        if cycle is None or cycle.response_complete:
            return ""
        return cycle.scope.get("state", {}).get("request_id", "")


def protocol_for(settings: Settings, cap: int) -> type[GuardedH11Protocol]:
    """The protocol class for these settings (with its own table of waiting connections)."""
    return type("ServiceH11Protocol", (GuardedH11Protocol,),
                {"header_timeout": settings.header_timeout, "max_connections": cap,
                 "waiting": {}})


def serve(app, settings: Settings, log_level: str = "info") -> None:
    """Run ``app`` on ``settings.host:port`` until SIGINT/SIGTERM."""
    import uvicorn

    nofile = raise_nofile()
    cap = connection_cap(nofile, settings.max_connections)
    log.info("connection limits", extra={"nofile": nofile, "max_connections": cap,
                                         "header_timeout": settings.header_timeout,
                                         "keep_alive_timeout": settings.keep_alive_timeout})
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=log_level, access_log=False,
        http=protocol_for(settings, cap),
        # uvicorn believes X-Forwarded-* from 127.0.0.1 by default; --trusted-proxy decides here
        proxy_headers=False,
        # the cap keeps connections near `cap`; this bounds the requests in flight (a
        # request's task may outlive its connection)
        limit_concurrency=2 * cap,
        timeout_keep_alive=settings.keep_alive_timeout, timeout_graceful_shutdown=10,
        # asyncio accepts up to `backlog` sockets in one go, before any of them can be shed
        backlog=accept_burst(cap))
    uvicorn.Server(config).run()
