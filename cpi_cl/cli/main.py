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

#: Command modules under ``cpi_cl.cli``; each defines ``register(subparsers)``.
COMMAND_MODULES = ("simulate_cmd", "optics_cmd", "refocus_cmd", "demo_cmd", "devices_cmd",
                   "info_cmd", "preview_cmd", "serve_cmd", "token_cmd", "submit_cmd",
                   "correlate_cmd", "batch_cmd")

EXIT_OK, EXIT_ERROR, EXIT_BAD_INPUT, EXIT_DEVICE, EXIT_EXISTS = 0, 1, 2, 3, 4


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cpi-cl",
        description="Correlation plenoptic imaging: simulate, correlate and refocus CPI data "
        "into 3D stacks with OpenCL.",
        epilog="Negative numbers: use the = form, e.g. --alpha=-0.3,0.2.",
    )
    parser.add_argument("--version", action="version", version=f"cpi-cl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(f"cpi_cl.cli.{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
