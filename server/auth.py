"""Bearer tokens: ``cpi_<id>_<secret>``; only sha256(secret) is stored, compared in constant time.

A token is looked up by its public id, then its secret's hash is compared with
:func:`hmac.compare_digest`, so neither a wrong secret nor an unknown id leaks through timing.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import time
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from .problems import Problem
from .store import Store

PREFIX = "cpi_"
SCOPES = ("all", "metrics")
_DUMMY_HASH = hashlib.sha256(b"no such token").hexdigest()


@dataclass(frozen=True)
class Principal:
    """Who is calling: every dataset and job belongs to one user; admins see all."""

    user: str
    admin: bool = False
    scope: str = "all"  #: "metrics": a token that reads /metrics and nothing else

    def owns(self, row: dict | None) -> bool:
        return row is not None and (self.admin or row["user"] == self.user)


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def check_user(user: str) -> str:
    """``user`` if it is a valid user name, else ValueError."""
    if not user or len(user) > 64 or not all(ch.isalnum() or ch in "-_." for ch in user):
        raise ValueError("user names are 1-64 letters, digits, '-', '_' or '.'")
    return user


def create_token(store: Store, user: str, *, admin: bool = False,
                 expires_in: float | None = None, scope: str = "all") -> str:
    """A new token for ``user`` (created if needed); the only time the secret is seen.

    ``expires_in`` seconds from now it stops working (None: never); a ``scope`` of
    ``"metrics"`` makes a token that reads ``/metrics`` and nothing else."""
    check_user(user)
    if expires_in is not None and not expires_in > 0:
        raise ValueError("a token's lifetime must be positive")
    if scope not in SCOPES:
        raise ValueError(f"token scopes are {', '.join(SCOPES)}")
    token_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    expires = None if expires_in is None else time.time() + expires_in
    store.add_token(user, token_id, _hash(secret), admin, expires=expires, scope=scope)
    return f"{PREFIX}{token_id}_{secret}"


def check_token(store: Store, token: str) -> Principal | None:
    """The principal a token stands for, or None (unknown, wrong secret, revoked, expired)."""
    token_id, secret = "", token
    if token.startswith(PREFIX) and token.count("_") >= 2:
        token_id, secret = token[len(PREFIX):].split("_", 1)
    row = store.token(token_id) if token_id else None
    expected = row["secret_hash"] if row is not None else _DUMMY_HASH
    ok = hmac.compare_digest(expected, _hash(secret))
    if row is None or not ok or row["revoked"]:
        return None
    if row["expires"] is not None and row["expires"] <= time.time():
        return None
    return Principal(row["user"], bool(row["admin"]) and row["scope"] == "all", row["scope"])


def _unauthorized(detail: str, error: str | None = None) -> Problem:
    challenge = 'Bearer realm="cpi-cl"' + (f', error="{error}"' if error else "")
    return Problem(401, "unauthorized", detail, headers={"WWW-Authenticate": challenge})


def _bearer(request: Request) -> Principal:
    """The principal of the request's bearer token, of any scope; 401 without a valid one."""
    state = request.app.state
    if state.settings.no_auth:
        return Principal("local", admin=True)
    header = request.headers.get("authorization")
    if not header:
        raise _unauthorized("missing Authorization: Bearer <token> header")
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise _unauthorized("the Authorization header must be 'Bearer <token>'", "invalid_request")
    who = check_token(state.store, token.strip())
    if who is None:
        raise _unauthorized("unknown, expired or revoked token", "invalid_token")
    request.state.user = who.user
    return who


def principal(request: Request) -> Principal:
    """FastAPI dependency: the caller, from ``Authorization: Bearer ...`` (or the laptop user
    in ``--no-auth`` mode)."""
    who = _bearer(request)
    if who.scope != "all":
        raise Problem(403, "insufficient-scope", f"this token's scope is {who.scope!r} only",
                      headers={"WWW-Authenticate": 'Bearer realm="cpi-cl", '
                               'error="insufficient_scope"'})
    return who


def optional_admin(request: Request) -> bool:
    """Whether the request carries a valid admin token (or the server runs ``--no-auth``);
    never refuses the request."""
    try:
        return _bearer(request).admin
    except Problem:
        return False


def metrics_reader(request: Request) -> None:
    """FastAPI dependency of ``/metrics``: open with ``--metrics-public``, else an admin token
    or a token of scope ``metrics``."""
    if request.app.state.settings.metrics_public:
        return
    who = _bearer(request)
    if not (who.admin or who.scope == "metrics"):
        raise Problem(403, "admin-only", "/metrics needs an admin token or a metrics token")


#: Route parameter type: ``who: Caller`` is the authenticated principal.
Caller = Annotated[Principal, Depends(principal)]
