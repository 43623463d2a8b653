"""``cpi-cl rechunk``: placeholder registered so that its owner can fill it in (replaced before landing)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    sub.add_parser("rechunk", help="(in progress)")
