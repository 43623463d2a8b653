"""``cpi-cl live --follow FOLDER --server URL``: push frame files to a live acquisition as the
acquisition software writes them.

Naming: a block of frames is a *pair* of files ``NAME_A.npy`` + ``NAME_B.npy`` (or ``.tif`` /
``.tiff`` stacks), ``[N, h, w]`` frames of D_A and D_B (``[N, w]`` for 1D detectors), the same
``N`` in both, of the acquisition's dtype. Pairs are pushed in the natural order of ``NAME``
(``run2`` before ``run10``), each once, and a pair is pushed only when every pair before it
was: a pair is *complete* when both files exist and hold all their frames (an ``.npy`` whose
size matches its header; a TIFF that reads whole and kept its size for one poll).

An acquisition of one sensor (``shape_b`` null: D_A and D_B are ``roi_a`` and ``roi_b`` of it)
takes one file per block instead, ``NAME.npy`` (or ``.tif`` / ``.tiff``): the sensor's frames,
pushed once. ``dtype: "bit1"`` acquisitions take 1-bit frames as 0/1 (bool or integer) ``[N, h,
w]`` files, packed on the way, or already bit-packed uint8 rows ``[N, h, ceil(w / 8)]`` (most
significant bit first, ``np.packbits(frames, axis=-1)``).

The state file ``FOLDER/.cpi-cl-live.json`` (written atomically) names the server and the
acquisition and records every pair pushed with the frame offset it got, and the pair being
pushed. A restart (of this command, or of the server) goes on where it stopped: the pair that
was being pushed is sent again with the same ``Live-Frame-Offset``s, which the server
acknowledges without counting its frames twice.

The first run needs ``--geometry FILE.json`` (the body of ``POST /live``: shapes, dtype,
pitches, unit, optics, planes...) or ``--live ID`` (an acquisition that exists); later runs
read the state file.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import time
from pathlib import Path

from cpi_cl.extras import require

STATE = ".cpi-cl-live.json"
SUFFIXES = (".npy", ".tif", ".tiff")
_PAIR = re.compile(r"^(?P<name>.+)_(?P<det>[AB])(?P<ext>\.npy|\.tiff?)$")
_SINGLE = re.compile(r"^(?P<name>[^.].*)(?P<ext>\.npy|\.tiff?)$")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("live", help="push frame files from a folder into a live acquisition "
                                    "on a cpi-cl service")
    p.add_argument("--follow", required=True, metavar="FOLDER",
                   help="folder the acquisition software writes NAME_A.npy + NAME_B.npy (or "
                        ".tif/.tiff) pairs into")
    p.add_argument("--server", default=os.environ.get("CPI_CL_SERVER", "http://127.0.0.1:8765"),
                   help="service URL (default $CPI_CL_SERVER or http://127.0.0.1:8765)")
    p.add_argument("--token", default=None, help="bearer token (default $CPI_CL_TOKEN)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--geometry", metavar="FILE.json",
                   help="start a new acquisition with this POST /live body (first run only)")
    g.add_argument("--live", metavar="ID", help="push into this existing acquisition")
    p.add_argument("--poll", type=float, default=1.0, metavar="SECONDS",
                   help="how often the folder is scanned (default 1)")
    p.add_argument("--once", action="store_true",
                   help="push the complete pairs there are now, then stop")
    p.add_argument("--idle-exit", type=float, default=None, metavar="SECONDS",
                   help="stop after this long without a new pair (default: follow until "
                        "interrupted)")
    p.add_argument("--finish", action="store_true",
                   help="when stopping, turn the acquisition into a dataset")
    p.add_argument("--refocus", action="store_true",
                   help="with --finish: also submit a refocus job at the acquisition's planes")
    p.add_argument("--quiet", action="store_true", help="no line per pushed pair")
    p.set_defaults(func=run)


def natural_key(name: str) -> list:
    """``run2`` before ``run10``: digit runs compare as numbers."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def scan_pairs(folder: Path) -> list[tuple[str, Path | None, Path | None]]:
    """``(NAME, A file, B file)`` for every NAME with at least one file, natural order."""
    found: dict[str, dict[str, Path]] = {}
    for f in folder.iterdir():
        m = _PAIR.match(f.name)
        if m and f.is_file():
            found.setdefault(m["name"], {})[m["det"]] = f
    return [(n, found[n].get("A"), found[n].get("B")) for n in sorted(found, key=natural_key)]


def scan_single(folder: Path) -> list[tuple[str, Path, Path]]:
    """``(NAME, file, file)`` for every ``NAME.npy``/``.tif``/``.tiff``, natural order (one
    sensor: the file is both detectors' frames)."""
    found = {}
    for f in folder.iterdir():
        m = _SINGLE.match(f.name)
        if m and f.is_file():
            found[m["name"]] = f
    return [(n, found[n], found[n]) for n in sorted(found, key=natural_key)]


def npy_complete(path: Path) -> bool:
    """Whether an ``.npy`` file holds every byte its header promises."""
    import numpy as np

    try:
        with open(path, "rb") as fh:
            version = np.lib.format.read_magic(fh)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, _fortran, dtype = read(fh)
            need = fh.tell() + int(np.prod(shape)) * dtype.itemsize
        return os.path.getsize(path) >= need
    except (OSError, ValueError, EOFError):
        return False


def read_frames(path: Path):
    """Frames of one file as an array (``.npy`` mapped read-only; TIFF read whole)."""
    import numpy as np

    if path.suffix == ".npy":
        return np.load(path, mmap_mode="r", allow_pickle=False)
    import tifffile

    return tifffile.imread(path)


class Follower:
    """The state file and the pushing of one folder (see the module docstring)."""

    def __init__(self, folder: Path, session, state: dict, quiet: bool = False) -> None:
        self.folder, self.session, self.state, self.quiet = folder, session, state, quiet
        self._sizes: dict[str, tuple[int, int]] = {}

    def save(self) -> None:
        from cpi_cl.system.atomic import atomic_path

        with atomic_path(self.folder / STATE, overwrite=True) as tmp:
            tmp.write_text(json.dumps(self.state, indent=1))

    def complete(self, name: str, a: Path | None, b: Path | None) -> bool:
        if a is None or b is None:
            return False
        if a.suffix == ".npy" and b.suffix == ".npy":
            return npy_complete(a) and npy_complete(b)
        try:
            sizes = (a.stat().st_size, b.stat().st_size)
        except OSError:
            return False
        stable = self._sizes.get(name) == sizes
        self._sizes[name] = sizes
        return stable and all(npy_complete(f) if f.suffix == ".npy" else True for f in (a, b))

    def push_pair(self, name: str, a_path: Path, b_path: Path, offset: int) -> int:
        """Push one pair from frame ``offset``; returns its frame count."""
        import numpy as np

        from cpi_cl.clients.live_client import wire_frames
        from cpi_cl.errors import CPIError

        info = self.session.info
        single = bool(info.get("single_sensor"))
        files = ((a_path, "a"),) if single else ((a_path, "a"), (b_path, "b"))
        parts = []
        for path, det in files:
            try:
                parts.append(wire_frames(info, det, read_frames(path)))
            except CPIError as exc:
                raise CPIError(f"{path.name}: {exc}") from None
        if not single and parts[0].shape[0] != parts[1].shape[0]:
            raise CPIError(f"{name}: {a_path.name} has {parts[0].shape[0]} frames and "
                           f"{b_path.name} {parts[1].shape[0]}")
        step = int(info["max_block_frames"])
        n = parts[0].shape[0]
        for k0 in range(0, n, step):
            k1 = min(k0 + step, n)
            self.session.push_block(b"".join(np.ascontiguousarray(p[k0:k1]).tobytes()
                                             for p in parts), offset + k0)
        return n

    def scan(self) -> list[tuple[str, Path | None, Path | None]]:
        """The blocks in the folder: pairs, or single files for a one-sensor acquisition."""
        if self.session.info.get("single_sensor"):
            return scan_single(self.folder)
        return scan_pairs(self.folder)

    def step(self) -> int:
        """Push every complete pair not pushed yet, in order; returns how many were pushed."""
        done = self.state.setdefault("done", {})
        pushed = 0
        pending = self.state.get("pending")
        for name, a, b in self.scan():
            if name in done:
                continue
            if not self.complete(name, a, b):
                break  # in order: nothing after an incomplete pair
            if pending and pending["name"] == name:
                offset = int(pending["offset"])  # a restart mid-pair: same offsets again
            else:
                offset = self.session.frames
                self.state["pending"] = {"name": name, "offset": offset}
                self.save()
            n = self.push_pair(name, a, b, offset)
            done[name] = {"offset": offset, "frames": n, "files": [a.name, b.name]}
            self.state["frames"] = offset + n
            self.state["pending"] = pending = None
            self.save()
            pushed += 1
            if not self.quiet:
                print(f"pushed {name}: {n} frames (frames {offset}..{offset + n - 1}; "
                      f"{self.session.frames} in the acquisition)", flush=True)
        return pushed


def run(args: argparse.Namespace) -> int:
    require("client")
    from cpi_cl.clients.live_client import LiveSession
    from cpi_cl.errors import CPIError

    folder = Path(args.follow)
    if not folder.is_dir():
        raise CPIError(f"--follow {folder}: not a folder")
    server = args.server.rstrip("/")
    state_file = folder / STATE
    state: dict = {}
    if state_file.exists():
        try:
            state = json.loads(state_file.read_text())
        except (OSError, ValueError) as exc:
            raise CPIError(f"{state_file}: unreadable state file ({exc}); move it away to "
                           "start a new acquisition") from exc
        if state.get("server") != server:
            raise CPIError(f"{folder} follows acquisition {state.get('live')} on "
                           f"{state.get('server')}, not {server}")
        if args.live and args.live != state.get("live"):
            raise CPIError(f"{folder} already follows acquisition {state.get('live')}")
        session = LiveSession(server, args.token, live_id=state["live"]).open()
    elif args.live:
        session = LiveSession(server, args.token, live_id=args.live).open()
    elif args.geometry:
        try:
            geometry = json.loads(Path(args.geometry).read_text())
        except ValueError as exc:
            raise CPIError(f"--geometry {args.geometry}: not JSON ({exc})") from exc
        session = LiveSession(server, args.token, geometry).open()
    else:
        raise CPIError("the first run in a folder needs --geometry FILE.json (a new "
                       "acquisition) or --live ID")
    state.update({"server": server, "live": session.id})
    follower = Follower(folder, session, state, args.quiet)
    follower.save()
    if not args.quiet:
        print(f"acquisition {session.id}: {session.frames} frames; page "
              f"{server}/static/live.html#live={session.id}", flush=True)
    last_new = time.monotonic()
    try:
        while True:
            if follower.step():
                last_new = time.monotonic()
            if args.once:
                # a TIFF pair is complete once its size held for one poll: look once more
                time.sleep(args.poll if any(
                    f.suffix != ".npy" for _, a, b in follower.scan() for f in (a, b) if f)
                    else 0)
                follower.step()
                break
            if args.idle_exit is not None and time.monotonic() - last_new > args.idle_exit:
                break
            time.sleep(args.poll)
        if args.finish:
            out = session.finish(refocus=args.refocus)
            print(f"dataset {out['dataset']['id']} ({session.frames} frames)"
                  + (f"; job {out['job']['jobID']}" if out.get("job") else ""), flush=True)
    finally:
        session.close()
    if not args.quiet:
        print(json.dumps({"live": session.id, "frames": session.frames,
                          "pairs": len(state.get("done", {}))}))
    return 0
