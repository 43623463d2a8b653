"""``cpi-cl token create --user NAME``: a bearer token for the service (printed last)."""

from __future__ import annotations

import argparse
from pathlib import Path

from cpi_cl.errors import CPIError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("token", help="manage the service's bearer tokens")
    tsub = p.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    c = tsub.add_parser("create", help="create a token for a user (created if new)")
    c.add_argument("--user", required=True, help="user name (letters, digits, - _ .)")
    c.add_argument("--data-dir", type=Path, default=None, help="the service's data folder")
    c.add_argument("--admin", action="store_true", help="admin scope: sees every user's data")
    c.set_defaults(func=run_create)


def run_create(args: argparse.Namespace) -> int:
    from server.auth import create_token
    from server.config import Settings, default_data_dir
    from server.store import Store

    settings = Settings(data_dir=(args.data_dir or default_data_dir()).resolve())
    settings.prepare()
    try:
        token = create_token(Store(settings.db_path), args.user, admin=args.admin)
    except ValueError as exc:
        raise CPIError(str(exc)) from exc
    print(f"token for {args.user}{' (admin)' if args.admin else ''} in {settings.data_dir}; "
          "it is shown only once:")
    print(token)
    return 0
