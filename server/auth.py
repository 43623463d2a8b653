"""Bearer tokens: ``cpi_<id>_<secret>``; only sha256(secret) is stored, compared in constant time.

A token is looked up by its public id, then its secret's hash is compared with
:func:`hmac.compare_digest`, so neither a wrong secret nor an unknown id leaks through timing.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request

from server.problems import Problem
from server.store import Store

PREFIX = "cpi_"
_DUMMY_HASH = hashlib.sha256(b"no such token").hexdigest()


@dataclass(frozen=True)
class Principal:
    """Who is calling: every dataset and job belongs to one user; admins see all."""

    user: str
    admin: bool = False

    def owns(self, row: dict | None) -> bool:
        return row is not None and (self.admin or row["user"] == self.user)


def _hash(secret: str) -> str:
    return hashlib.sha256(secret.encode()).hexdigest()


def create_token(store: Store, user: str, *, admin: bool = False) -> str:
    """A new token for ``user`` (created if needed); the only time the secret is seen."""
    if not user or len(user) > 64 or not all(ch.isalnum() or ch in "-_." for ch in user):
        raise ValueError("user names are 1-64 letters, digits, '-', '_' or '.'")
    token_id = secrets.token_hex(6)
    secret = secrets.token_urlsafe(32)
    store.add_token(user, token_id, _hash(secret), admin)
    return f"{PREFIX}{token_id}_{secret}"


def check_token(store: Store, token: str) -> Principal | None:
    """The principal a token stands for, or None."""
    token_id, secret = "", token
    if token.startswith(PREFIX) and token.count("_") >= 2:
        token_id, secret = token[len(PREFIX):].split("_", 1)
    row = store.token(token_id) if token_id else None
    expected = row["secret_hash"] if row is not None else _DUMMY_HASH
    ok = hmac.compare_digest(expected, _hash(secret))
    if row is None or not ok or row["revoked"]:
        return None
    return Principal(row["user"], bool(row["admin"]))


def _unauthorized(detail: str, error: str | None = None) -> Problem:
    challenge = 'Bearer realm="cpi-cl"' + (f', error="{error}"' if error else "")
    return Problem(401, "unauthorized", detail, headers={"WWW-Authenticate": challenge})


def principal(request: Request) -> Principal:
    """FastAPI dependency: the caller, from ``Authorization: Bearer ...`` (or the laptop user
    in ``--no-auth`` mode)."""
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
        raise _unauthorized("unknown or revoked token", "invalid_token")
    request.state.user = who.user
    return who


#: Route parameter type: ``who: Caller`` is the authenticated principal.
Caller = Annotated[Principal, Depends(principal)]
