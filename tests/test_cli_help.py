"""Every option has a help text (``--engine``,
``--interpolation``, ``--pitch-a``, ``--seed``), read from the real parser of each command."""

from __future__ import annotations

import argparse

import pytest

from cpi_cl.cli.main import build_parser

OPTIONS = {
    "refocus": ("--engine", "--interpolation", "--no-correction"),
    "demo": ("--engine",),
    "submit": ("--interpolation", "--no-correction", "--reupload"),
    "simulate": ("--pitch-a", "--pitch-b", "--seed"),
}


def _subparser(name: str) -> argparse.ArgumentParser:
    parser = build_parser(name)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sub.choices[name]


@pytest.mark.parametrize(("command", "option"),
                         [(c, o) for c, opts in OPTIONS.items() for o in opts])
def test_option_has_a_help_text(command, option):
    p = _subparser(command)
    action = next(a for a in p._actions if option in a.option_strings)
    assert action.help and len(action.help) > 10, f"cpi-cl {command} {option} has no help"
    shown = " ".join(p.format_help().split())  # argparse formats it (a stray % would raise)
    assert " ".join(action.help.split()[:4]) in shown


def test_every_serve_limit_has_a_help_text():
    """Operators read ``cpi-cl serve --help`` to set the limits: none may be bare."""
    p = _subparser("serve")
    bare = [a.option_strings[0] for a in p._actions
            if a.option_strings and a.help in (None, "") and a.dest != "help"]
    assert not bare, f"serve options without help: {bare}"
    p.format_help()  # a stray % in a help string would raise here
