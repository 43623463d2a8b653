"""Entry point of ``cpi-cl``.

Exit codes: 0 success; 2 bad input or usage (a message names the problem); 3 no usable OpenCL
device or a device failure; 4 an output file exists (use ``--overwrite``); 1 anything else.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from cpi_cl import __version__
from cpi_cl.errors import CPIError, DeviceError

#: Subcommands; ``cpi_cl.cli.<name>_cmd`` (``-`` spelt ``_``) defines ``register(subparsers)``
#: for each.
COMMANDS = ("simulate", "optics", "refocus", "check-setup", "demo", "devices", "info", "preview",
            "serve", "token", "submit", "correlate", "batch", "rechunk", "live")

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_DEVICE, EXIT_EXISTS = 0, 1, 2, 3, 4


class _Parser(argparse.ArgumentParser):
    """argparse, with a hint where a negative number was taken for an option: ``--alpha
    -0.3,0.2`` reads ``-0.3,0.2`` as a flag and says only "expected one argument"."""

    def error(self, message: str):
        if message.endswith("expected one argument"):
            message += " (for a negative number use the = form, e.g. --alpha=-0.3,0.2)"
        super().error(message)


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The ``cpi-cl`` parser; with ``only`` (a name in COMMANDS) just that subcommand is
    registered, so a run imports the one command module it needs (each pulls in its own
    writers, engines or server) instead of all of them."""
    parser = _Parser(
        prog="cpi-cl",
        description="Correlation plenoptic imaging: simulate, correlate and refocus CPI data "
        "into 3D stacks with OpenCL.",
        epilog="Negative numbers: use the = form, e.g. --alpha=-0.3,0.2.",
    )
    parser.add_argument("--version", action="version", version=f"cpi-cl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in (only,) if only in COMMANDS else COMMANDS:
        importlib.import_module(f"cpi_cl.cli.{name.replace('-', '_')}_cmd").register(sub)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand that ``argv`` names (its first word), or None for top-level options
    such as ``--version``, which then need no command module at all."""
    if argv and argv[0] == "--version":
        return "--version"
    return argv[0] if argv and argv[0] in COMMANDS else None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command_of(argv)
    if command == "--version":
        print(f"cpi-cl {__version__}")
        return EXIT_OK
    parser = build_parser(command)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return int(args.func(args) or 0)
    except FileExistsError as exc:
        print(f"cpi-cl: error: {exc}", file=sys.stderr)
        return EXIT_EXISTS
    except CPIError as exc:
        print(f"cpi-cl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except DeviceError as exc:
        print(f"cpi-cl: device error: {exc}", file=sys.stderr)
        return EXIT_DEVICE
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError, PermissionError) as exc:
        print(f"cpi-cl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("cpi-cl: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `cpi-cl info FILE | head`: the reader went away
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
