"""``cpi-cl token create|list|revoke``: the service's bearer tokens (a secret is printed once)."""

from __future__ import annotations

import argparse
import re
import time
from pathlib import Path

from cpi_cl.errors import CPIError

_UNITS = {"s": 1, "m": 60, "h": 3600, "d": 86400, "w": 7 * 86400}


def parse_duration(text: str) -> float:
    """Seconds in ``90``, ``90s``, ``15m``, ``12h``, ``30d`` or ``2w`` (positive)."""
    m = re.fullmatch(r"([0-9]+(?:\.[0-9]+)?)([smhdw]?)", text.strip())
    if not m or float(m.group(1)) <= 0:
        raise argparse.ArgumentTypeError(
            f"expected a positive duration like 90s, 15m, 12h, 30d or 2w, got {text!r}")
    return float(m.group(1)) * _UNITS[m.group(2) or "s"]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("token", help="manage the service's bearer tokens")
    tsub = p.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    c = tsub.add_parser("create", help="create a token for a user (created if new)")
    c.add_argument("--user", required=True, help="user name (letters, digits, - _ .)")
    c.add_argument("--admin", action="store_true", help="admin scope: sees every user's data")
    c.add_argument("--metrics", action="store_true",
                   help="a token that reads /metrics and nothing else (for a Prometheus scraper)")
    c.add_argument("--expires-in", type=parse_duration, default=None, metavar="DURATION",
                   help="the token stops working after DURATION (90s, 15m, 12h, 30d, 2w); "
                   "default: never")
    c.set_defaults(func=run_create)
    ls = tsub.add_parser("list", help="list tokens (ids, users, state; never secrets)")
    ls.add_argument("--user", default=None, help="only this user's tokens")
    ls.set_defaults(func=run_list)
    r = tsub.add_parser("revoke", help="revoke tokens by id, or every token of a user")
    r.add_argument("ids", nargs="*", metavar="ID",
                   help="token ids (the part after cpi_, as `token list` shows)")
    r.add_argument("--user", default=None, help="revoke every token of this user")
    r.set_defaults(func=run_revoke)
    for q in (c, ls, r):
        q.add_argument("--data-dir", type=Path, default=None, help="the service's data folder")


def _store(args: argparse.Namespace):
    from cpi_cl.extras import require

    require("service")  # the tokens are the service's (cpi_cl.server.auth)
    from cpi_cl.server.config import Settings, default_data_dir, private_umask
    from cpi_cl.server.store import Store

    private_umask()
    settings = Settings(data_dir=(args.data_dir or default_data_dir()).resolve())
    settings.prepare()
    return settings, Store(settings.db_path)


def run_create(args: argparse.Namespace) -> int:
    from cpi_cl.extras import require

    require("service")
    from cpi_cl.server.auth import create_token

    if args.admin and args.metrics:
        raise CPIError("a token is --admin or --metrics, not both")
    settings, store = _store(args)
    try:
        token = create_token(store, args.user, admin=args.admin, expires_in=args.expires_in,
                             scope="metrics" if args.metrics else "all")
    except ValueError as exc:
        raise CPIError(str(exc)) from exc
    what = " (admin)" if args.admin else " (metrics only)" if args.metrics else ""
    until = "" if args.expires_in is None else \
        f", valid until {_when(time.time() + args.expires_in)}"
    print(f"token for {args.user}{what} in {settings.data_dir}{until}; it is shown only once:")
    print(token)
    return 0


def _when(t: float | None) -> str:
    return "never" if t is None else time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def state_of(row: dict, t: float) -> str:
    """``active``, ``revoked`` or ``expired``."""
    if row["revoked"]:
        return "revoked"
    if row["expires"] is not None and row["expires"] <= t:
        return "expired"
    return "active"


def run_list(args: argparse.Namespace) -> int:
    _, store = _store(args)
    rows = store.tokens(args.user)
    t = time.time()
    print(f"{'ID':<12}  {'USER':<20}  {'SCOPE':<7}  {'CREATED':<20}  {'EXPIRES':<20}  STATE")
    for row in rows:
        scope = "admin" if row["admin"] and row["scope"] == "all" else row["scope"]
        print(f"{row['id']:<12}  {row['user']:<20}  {scope:<7}  {_when(row['created']):<20}  "
              f"{_when(row['expires']):<20}  {state_of(row, t)}")
    return 0


def run_revoke(args: argparse.Namespace) -> int:
    if bool(args.ids) == (args.user is not None):
        raise CPIError("name token ids or --user, not both and not neither")
    _, store = _store(args)
    if args.user is not None:
        n = store.revoke_tokens(user=args.user)
        print(f"revoked {n} token(s) of {args.user}")
        return 0
    unknown = []
    for token_id in args.ids:
        token_id = token_id.removeprefix("cpi_").split("_")[0]
        if store.token(token_id) is None:
            unknown.append(token_id)
        elif store.revoke_tokens(token_id=token_id):
            print(f"revoked {token_id}")
        else:
            print(f"{token_id} was already revoked")
    if unknown:
        raise CPIError(f"no token {', '.join(unknown)}")
    return 0
