"""Hostile inputs of the standing attack suite (tests/test_attack_suite.py) and the tally that
classifies the server's answers.

Every case says what a correct server must do with it: ``refuse`` (a 4xx problem, optionally
one of a few exact statuses) or ``any`` (a 2xx or a 4xx, but never a 5xx). Each case also names
the security finding it reproduces, so that a failure points at the fix it needs.
"""

from __future__ import annotations

import base64
import io
import json
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import requests

MiB = 1 << 20
GiB = 1 << 30
TUS = {"Tus-Resumable": "1.0.0"}
VERDICTS = ("4xx", "2xx-ok", "5xx", "accepted-bad", "wrong-status")


# --- classification -----------------------------------------------------------------------------
@dataclass
class Outcome:
    """One hostile request and what became of it."""

    category: str
    case: str
    status: int | None  #: None: no answer (connection dropped or timed out)
    verdict: str  #: one of VERDICTS
    finding: str = ""  #: the security finding it reproduces ("" for regression probes)
    note: str = ""

    def line(self) -> str:
        tag = f" [finding {self.finding}]" if self.finding else ""
        return f"{self.category}/{self.case}: {self.status} {self.verdict}{tag} {self.note}"


@dataclass
class Tally:
    """All outcomes of a run, per category, in the order they were tried."""

    outcomes: list[Outcome] = field(default_factory=list)

    def record(self, category: str, case: str, answer: requests.Response | Exception | int | None,
               *, expect: str = "refuse", allowed: set[int] | frozenset[int] | None = None,
               finding: str = "", violation: str | None = None) -> Outcome:
        """Classify ``answer``: 5xx or no answer is bad; a ``violation`` (a post-check that
        found harm: data echoed, moved, lost, memory blown) is accepted-bad; a 4xx is good
        unless ``allowed`` names the exact statuses; a 2xx/3xx is good only if ``expect`` is
        ``any``."""
        note = ""
        if isinstance(answer, requests.Response):
            status: int | None = answer.status_code
            if status >= 400:
                note = _detail(answer)
        elif isinstance(answer, Exception):
            status, note = None, f"no answer: {type(answer).__name__}: {answer}"[:200]
        else:
            status = answer
        if status is None or status >= 500:
            verdict = "5xx"
        elif violation:
            verdict, note = "accepted-bad", violation
        elif status >= 400:
            verdict = "4xx"
            if allowed is not None and status not in allowed:
                verdict, note = "wrong-status", f"wanted {sorted(allowed)}; {note}"
        else:
            verdict = "2xx-ok" if expect == "any" else "accepted-bad"
            if verdict == "accepted-bad":
                note = "accepted where a refusal was required"
        out = Outcome(category, case, status, verdict, finding, note)
        self.outcomes.append(out)
        return out

    def categories(self) -> list[str]:
        return list(dict.fromkeys(o.category for o in self.outcomes))

    def of(self, category: str) -> list[Outcome]:
        return [o for o in self.outcomes if o.category == category]

    def bad(self, category: str | None = None) -> list[Outcome]:
        rows = self.outcomes if category is None else self.of(category)
        return [o for o in rows if o.verdict in ("5xx", "accepted-bad", "wrong-status")]

    def table(self) -> str:
        """Counts per category and in total, as a Markdown table."""
        head = ["category", "tried", *VERDICTS]
        rows = []
        for c in [*self.categories(), None]:
            outs = self.outcomes if c is None else self.of(c)
            counts = [sum(o.verdict == v for o in outs) for v in VERDICTS]
            rows.append(["**total**" if c is None else c, str(len(outs)), *map(str, counts)])
        widths = [max(len(r[k]) for r in [head, *rows]) for k in range(len(head))]

        def fmt(r: list[str]) -> str:
            return "| " + " | ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) + " |"

        sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
        return "\n".join([fmt(head), sep, *map(fmt, rows)])

    def report(self) -> str:
        lines = [self.table()]
        if self.bad():
            lines += ["", "bad answers:", *("  " + o.line() for o in self.bad())]
        return "\n".join(lines)

    def save(self, path: Path) -> None:
        path.write_text(self.report() + "\n\n" + json.dumps(
            [o.__dict__ for o in self.outcomes], indent=1) + "\n")


def _detail(r: requests.Response) -> str:
    try:
        return str(r.json().get("detail", ""))[:160]
    except ValueError:
        return r.text[:160]


# --- tus helpers --------------------------------------------------------------------------------
def b64(v: str | bytes) -> str:
    return base64.b64encode(v.encode() if isinstance(v, str) else v).decode()


def metadata(**kv: str) -> str:
    """``Upload-Metadata`` header value."""
    return ",".join(f"{k} {b64(v)}" for k, v in kv.items())


# --- hostile dataset files ----------------------------------------------------------------------
@dataclass(frozen=True)
class HostileFile:
    """A file an attacker uploads; ``expect`` is what the server must answer at its last PATCH."""

    case: str
    filename: str
    data: bytes
    finding: str = ""
    meta: dict[str, str] = field(default_factory=dict)
    expect: str = "refuse"


def npy_bytes(arr: np.ndarray) -> bytes:
    from numpy.lib import format as npf

    bio = io.BytesIO()
    npf.write_array(bio, np.asarray(arr), allow_pickle=False)
    return bio.getvalue()


def npy_raw(header: str, payload: bytes = b"", version: tuple[int, int] = (1, 0),
            magic: bytes = b"\x93NUMPY", header_len: int | None = None) -> bytes:
    """A ``.npy`` with a hand-written header dict literal (may be anything)."""
    h = header.encode("latin1")
    h += b" " * ((-(len(magic) + 4 + len(h) + 1)) % 64) + b"\n"
    n = len(h) if header_len is None else header_len
    size = struct.pack("<H", n) if version == (1, 0) else struct.pack("<I", n)
    return magic + bytes(version) + size + h + payload


@dataclass(frozen=True)
class Member:
    """One entry of a hand-built zip: raw (already compressed) bytes, their CRC and size."""

    name: str
    raw: bytes
    crc: int
    size: int
    method: int = 0  #: 0 stored, 8 deflate, anything else: as declared


def stored(name: str, data: bytes) -> Member:
    return Member(name, data, zlib.crc32(data), len(data))


def build_zip(members: list[Member]) -> bytes:
    """A zip file from raw members (no zip64; every member under 4 GiB)."""
    out, central = bytearray(), bytearray()
    for m in members:
        name = m.name.encode()
        offset = len(out)
        out += struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, m.method, 0, 0x21, m.crc,
                           len(m.raw), m.size, len(name), 0) + name + m.raw
        central += struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, m.method, 0, 0x21,
                               m.crc, len(m.raw), m.size, len(name), 0, 0, 0, 0, 0,
                               offset) + name
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members), len(central),
                      len(out), 0)
    return bytes(out + central + end)


def deflate_zeros_member(name: str, header: bytes, zeros: int) -> Member:
    """``header`` then ``zeros`` zero bytes, deflated; built in ~1 s for a GiB: after a full flush
    the compressor's output for each further zero block is the same bytes, so one block's
    output is repeated instead of compressing the whole GiB."""
    block = 1 << 20
    assert zeros % block == 0
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(header) + c.flush(zlib.Z_FULL_FLUSH)
    z = bytes(block)
    one = c.compress(z) + c.flush(zlib.Z_FULL_FLUSH)
    raw = head + one * (zeros // block) + c.flush()
    crc = zlib.crc32(header)
    for _ in range(zeros // block):
        crc = zlib.crc32(z, crc)
    return Member(name, raw, crc, len(header) + zeros, method=8)


def npz_of(**arrays: np.ndarray) -> bytes:
    bio = io.BytesIO()
    np.savez(bio, **arrays)
    return bio.getvalue()


def h5_of(build: Callable) -> bytes:
    """An HDF5 file image made in memory by ``build(f)``."""
    import h5py

    bio = io.BytesIO()
    with h5py.File(bio, "w") as f:
        build(f)
    return bio.getvalue()


def tif_of(arr: np.ndarray, **kw) -> bytes:
    import tifffile

    bio = io.BytesIO()
    tifffile.imwrite(bio, arr, **kw)
    return bio.getvalue()


def hostile_files(victims: dict[str, str], good_npz: bytes, good_h5: bytes,
                  rng: np.random.Generator) -> list[HostileFile]:
    """The hostile uploads. ``victims``: absolute paths an attacker wants to read (``store``:
    the SQLite store, ``h5``: another user's HDF5 dataset, ``h5_shape``: its gamma's shape as
    a comma list, ``npz``: another user's npz)."""
    import h5py

    store, other_h5 = victims["store"], victims["h5"]
    shape = tuple(int(v) for v in victims["h5_shape"].split(","))
    size_store = os.path.getsize(store)
    pitches = {"pitch_a": "0.2", "pitch_b": "0.2"}
    g4 = np.ones((4, 4, 4, 4), np.float32)
    F: list[HostileFile] = []

    def h5(case: str, build: Callable, finding: str = "", expect: str = "refuse") -> None:
        F.append(HostileFile(case, f"{case}.h5", h5_of(build), finding, expect=expect))

    def with_pitch(f) -> None:
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.2

    # finding 1: reading elsewhere through HDF5 storage features
    def external_store(f):
        with_pitch(f)
        f.create_dataset("gamma", shape=(1, size_store), dtype="u1",
                         external=[(store, 0, size_store)])
    h5("h5-external-storage-store", external_store, "1")

    def external_other(f):
        with_pitch(f)
        n = os.path.getsize(other_h5)
        f.create_dataset("gamma", shape=(1, n), dtype="u1", external=[(other_h5, 0, n)])
    h5("h5-external-storage-other-user", external_other, "1")

    def external_relative(f):
        with_pitch(f)
        f.create_dataset("gamma", shape=(1, 64), dtype="u1",
                         external=[("../../store.sqlite", 0, 64)])
    h5("h5-external-storage-relative", external_relative, "1")

    def external_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_b"] = 0.2
        f.create_dataset("pitch_a", shape=(1,), dtype="u1", external=[(store, 0, 1)])
    h5("h5-external-storage-pitch", external_pitch, "1")

    def vds(f):
        with_pitch(f)
        layout = h5py.VirtualLayout(shape=shape, dtype="f4")
        layout[...] = h5py.VirtualSource(other_h5, "gamma", shape=shape)
        f.create_virtual_dataset("gamma", layout, fillvalue=0)
    h5("h5-virtual-dataset", vds, "1")

    def vds_self(f):
        with_pitch(f)
        f.create_dataset("real", data=g4)
        layout = h5py.VirtualLayout(shape=g4.shape, dtype="f4")
        layout[...] = h5py.VirtualSource(".", "real", shape=g4.shape)
        f.create_virtual_dataset("gamma", layout, fillvalue=0)
    h5("h5-virtual-dataset-same-file", vds_self, "1")

    def ext_link(f):
        with_pitch(f)
        f["gamma"] = h5py.ExternalLink(other_h5, "/gamma")
    h5("h5-external-link", ext_link, "1")

    def ext_link_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_b"] = 0.2
        f["pitch_a"] = h5py.ExternalLink(other_h5, "/pitch_a")
    h5("h5-external-link-pitch", ext_link_pitch, "1")

    def soft_dangling(f):
        with_pitch(f)
        f["gamma"] = h5py.SoftLink("/nowhere/gamma")
    h5("h5-soft-link-dangling", soft_dangling, "2")

    def soft_inside(f):
        with_pitch(f)
        f.create_dataset("real", data=g4)
        f["gamma"] = h5py.SoftLink("/real")
    h5("h5-soft-link-inside-file", soft_inside, expect="any")

    # finding 2: exceptions that escaped validation (500, then a start-up that fails)
    def group_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_b"] = 0.2
        f.create_group("pitch_a")
    h5("h5-group-as-pitch_a", group_pitch, "2")

    def group_gamma(f):
        with_pitch(f)
        f.create_group("gamma")
    h5("h5-group-as-gamma", group_gamma)

    def ref_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_b"] = 0.2
        f.attrs["pitch_a"] = f["gamma"].ref
    h5("h5-reference-as-pitch_a", ref_pitch, "2")

    def str_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_a"] = "wide"
        f.attrs["pitch_b"] = 0.2
    h5("h5-string-pitch_a", str_pitch, "2")

    for label, value in (("zero", 0.0), ("negative", -1.0), ("nan", float("nan")),
                         ("inf", float("inf"))):
        def bad_pitch(f, value=value):
            f.create_dataset("gamma", data=g4)
            f.attrs["pitch_a"] = value
            f.attrs["pitch_b"] = 0.2
        h5(f"h5-pitch_a-{label}", bad_pitch, "2")

    def pitch_matrix(f):
        f.create_dataset("gamma", data=g4)
        f.create_dataset("pitch_a", data=np.ones((2, 2)))
        f.attrs["pitch_b"] = 0.2
    h5("h5-pitch_a-matrix", pitch_matrix)

    for label, dt in (("complex", np.complex64), ("bool", np.bool_),
                      ("compound", np.dtype([("a", "<f4"), ("b", "<f4")])),
                      ("string", np.dtype("S4"))):
        def bad_dtype(f, dt=dt):
            with_pitch(f)
            f.create_dataset("gamma", shape=(4, 4), dtype=dt)
        h5(f"h5-gamma-{label}", bad_dtype)

    for label, shp in (("scalar", ()), ("3d", (4, 4, 4)), ("empty-axis", (4, 0, 4, 4)),
                       ("5d", (2, 2, 2, 2, 2))):
        def bad_shape(f, shp=shp):
            with_pitch(f)
            f.create_dataset("gamma", shape=shp, dtype="f4")
        h5(f"h5-gamma-{label}", bad_shape)

    # finding 4: size bombs in HDF5 (chunked pitch read in full, declared and compressed gamma)
    def huge_pitch(f):
        f.create_dataset("gamma", data=g4)
        f.attrs["pitch_b"] = 0.2
        f.create_dataset("pitch_a", shape=(1 << 27,), dtype="f8", chunks=(1 << 20,),
                         compression="gzip", fillvalue=1.0)  # 1 GiB when read
    h5("h5-huge-chunked-pitch_a", huge_pitch, "4")

    def declared(f):
        with_pitch(f)
        f.create_dataset("gamma", shape=(1000, 1000, 1000, 1000), dtype="f4",
                         chunks=(1, 1, 100, 100))
    h5("h5-declared-1000^4-gamma", declared, "4")

    def compressed(f):
        with_pitch(f)
        d = f.create_dataset("gamma", shape=(4096, 4096), dtype="f4", chunks=(512, 4096),
                             compression="gzip")
        for k in range(0, 4096, 512):
            d[k:k + 512] = 0.0  # 64 MiB of Gamma in a few hundred kB
    h5("h5-compressed-64MiB-gamma", compressed, "4")

    F.append(HostileFile("h5-random-bytes", "random.h5", rng.bytes(3000), "2"))
    F.append(HostileFile("h5-truncated", "cut.h5", good_h5[: len(good_h5) // 2], "2"))
    F.append(HostileFile("h5-magic-then-garbage", "magic.h5",
                         b"\x89HDF\r\n\x1a\n" + rng.bytes(3000), "2"))

    # npz: decompression bomb, broken members, bad arrays
    bomb_header = npy_raw("{'descr': '<f4', 'fortran_order': False, 'shape': (16384, 16384), }")
    F.append(HostileFile("npz-zip-bomb-1GiB-gamma", "bomb.npz", build_zip([
        deflate_zeros_member("gamma.npy", bomb_header, GiB),
        stored("pitch_a.npy", npy_bytes(np.float64(0.2))),
        stored("pitch_b.npy", npy_bytes(np.float64(0.2)))]), "4"))
    member = npy_bytes(g4)
    F.append(HostileFile("npz-unsupported-compression", "aes.npz", build_zip([
        Member("gamma.npy", member, zlib.crc32(member), len(member), method=99),
        stored("pitch_a.npy", npy_bytes(np.float64(0.2))),
        stored("pitch_b.npy", npy_bytes(np.float64(0.2)))]), "2"))
    lying = Member("gamma.npy", member, zlib.crc32(member) ^ 1, len(member))
    F.append(HostileFile("npz-bad-crc", "crc.npz", build_zip([
        lying, stored("pitch_a.npy", npy_bytes(np.float64(0.2))),
        stored("pitch_b.npy", npy_bytes(np.float64(0.2)))]), "2"))
    F.append(HostileFile("npz-random-bytes", "random.npz", rng.bytes(3000)))
    F.append(HostileFile("npz-truncated", "cut.npz", good_npz[: len(good_npz) * 3 // 5]))
    F.append(HostileFile("npz-empty-zip", "empty.npz", build_zip([])))
    F.append(HostileFile("npz-no-gamma", "nog.npz", npz_of(pitch_a=np.float64(0.2),
                                                          pitch_b=np.float64(0.2))))
    for label, arrays in (
            ("pitch_a-zero", {"pitch_a": np.float64(0.0)}),
            ("pitch_a-nan", {"pitch_a": np.float64("nan")}),
            ("pitch_a-negative", {"pitch_a": np.float64(-0.2)}),
            ("pitch_a-three", {"pitch_a": np.ones(3)}),
            ("pitch_a-string", {"pitch_a": np.array("wide")}),
            ("gamma-complex", {"gamma": g4.astype(np.complex64)}),
            ("gamma-bool", {"gamma": g4.astype(bool)}),
            ("gamma-3d", {"gamma": np.ones((4, 4, 4), np.float32)}),
            ("gamma-empty", {"gamma": np.ones((4, 0, 4, 4), np.float32)})):
        arrays = {"gamma": g4, "pitch_a": np.float64(0.2), "pitch_b": np.float64(0.2), **arrays}
        F.append(HostileFile(f"npz-{label}", f"{label}.npz", npz_of(**arrays), "2"))
    obj = npy_raw("{'descr': '|O', 'fortran_order': False, 'shape': (1,), }", b"\0" * 8)
    F.append(HostileFile("npz-object-gamma", "obj.npz", build_zip([
        stored("gamma.npy", obj), stored("pitch_a.npy", npy_bytes(np.float64(0.2))),
        stored("pitch_b.npy", npy_bytes(np.float64(0.2)))])))

    # npy: malformed headers (the format's own parser must never be the one that fails)
    def npy(case: str, data: bytes, finding: str = "") -> None:
        F.append(HostileFile(case, f"{case}.npy", data, finding, meta=dict(pitches)))

    hdr = "{'descr': '<f4', 'fortran_order': False, 'shape': %s, }"
    npy("npy-bad-magic", b"\x93NUMPX" + npy_bytes(g4)[6:])
    npy("npy-version-9", npy_raw(hdr % "(4, 4)", bytes(64), version=(9, 9)))
    npy("npy-header-past-eof", npy_raw(hdr % "(4, 4)", header_len=60000))
    npy("npy-header-v2-4GiB", npy_raw(hdr % "(4, 4)", version=(2, 0), header_len=2**32 - 1))
    npy("npy-header-not-a-dict", npy_raw("__import__('os').system('true')", bytes(64)))
    npy("npy-header-no-shape", npy_raw("{'descr': '<f4', 'fortran_order': False, }",
                                       bytes(64)))
    npy("npy-negative-shape", npy_raw(hdr % "(-4, -4)", bytes(64)))
    npy("npy-overflowing-shape", npy_raw(hdr % "(2**70,)", bytes(64)))
    npy("npy-shape-huge-int", npy_raw(hdr % f"({2**70}, 1)", bytes(64)), "6")
    npy("npy-shape-wraps-to-zero", npy_raw(hdr % f"({2**32}, {2**32}, 1, 1)"), "4")
    npy("npy-shape-wraps-to-size", npy_raw(hdr % f"({2**62 + 4}, 4, 1, 1)", bytes(64)), "4")
    npy("npy-declared-1000^4", npy_raw(hdr % "(1000, 1000, 1000, 1000)", bytes(64)), "4")
    npy("npy-shape-float", npy_raw(hdr % "(4.5, 4)", bytes(72)))
    npy("npy-shape-string", npy_raw(hdr % "('4', '4')", bytes(64)))
    npy("npy-object-dtype", npy_raw("{'descr': '|O', 'fortran_order': False, 'shape': (4,), }",
                                    bytes(32)))
    npy("npy-descr-garbage", npy_raw("{'descr': 'zz9', 'fortran_order': False, 'shape': (4,), }",
                                     bytes(16)))
    npy("npy-descr-structured", npy_raw(
        "{'descr': [('a', '<f4'), ('b', '<f4')], 'fortran_order': False, 'shape': (4, 4), }",
        bytes(128)))
    npy("npy-descr-datetime", npy_raw(
        "{'descr': '<M8[s]', 'fortran_order': False, 'shape': (4, 4), }", bytes(128)))
    npy("npy-fortran-order-string", npy_raw(
        "{'descr': '<f4', 'fortran_order': 'yes', 'shape': (4, 4), }", bytes(64)))
    npy("npy-truncated", npy_bytes(g4)[:-100])
    npy("npy-random-bytes", rng.bytes(3000))
    npy("npy-empty-header", npy_raw("", bytes(64)))
    for label, value in (("zero", "0"), ("negative", "-0.2")):
        F.append(HostileFile(f"npy-pitch_a-{label}", f"p{label}.npy", npy_bytes(g4), "2",
                             meta={**pitches, "pitch_a": value}))

    # TIFF frames: random and broken files, declared and compressed size bombs
    F.append(HostileFile("tif-random-3KB", "x.tif", rng.bytes(3000), "2"))
    F.append(HostileFile("tif-little-endian-garbage", "le.tif", b"II*\0" + rng.bytes(3000), "2"))
    F.append(HostileFile("tif-big-endian-garbage", "be.tif", b"MM\0*" + rng.bytes(3000), "2"))
    F.append(HostileFile("tif-ifd-past-eof", "ifd.tif", b"II*\0" + struct.pack("<I", 10**9)
                         + bytes(64), "2"))
    good_tif = tif_of(np.ones((3, 8, 8), np.uint16), photometric="minisblack")
    F.append(HostileFile("tif-truncated", "cut.tif", good_tif[: len(good_tif) // 2], "2"))
    F.append(HostileFile("tif-compressed-64MiB-frames", "bomb.tif",
                         tif_of(np.zeros((2, 4096, 4096), np.uint16), compression="zlib"), "4"))
    F.append(HostileFile("tif-2d-single-page", "one.tif", tif_of(np.ones((8, 8), np.uint16))))
    return F
