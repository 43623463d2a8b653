"""One set of hostile files, fed to every reader of uploaded bytes: the dataset readers
(:func:`cpi_cl.files.dataset_files.inspect`, the service's registration check, and
:func:`cpi_cl.files.dataset.load_dataset`) and the frame sources
(:func:`cpi_cl.correlation.open_frames`,
every frame read). Each reader must refuse each file with its CPIError (DatasetError for
datasets, FramesError for frames): never accept it, never crash with another exception or a
MemoryError, never read another file's bytes, never hang.

The files are those of the standing attack suite (:func:`tests.attack_cases.hostile_files`,
the container attacks among them) plus files whose only fault is the container: a Gamma that is
also a valid frame stack (2D float32), so that a reader which skips a container check accepts
the file instead of refusing it for its shape or dtype."""

from __future__ import annotations

import contextlib
import signal
import struct
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest

from cpi_cl.correlation import open_frames
from cpi_cl.errors import DatasetError, FramesError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.files.dataset_files import check_metadata, inspect
from tests.attack_cases import (
    HostileFile,
    Member,
    build_zip,
    deflate_zeros_member,
    h5_of,
    hostile_files,
    npy_bytes,
    npy_raw,
    npz_of,
    stored,
    tif_of,
)

LIMIT = 16 << 20  #: uncompressed bytes each reader is allowed (the service's limit)
SECONDS = 60  #: a reader that takes longer on these small files hangs
#: another user's bytes, a recognisable float32 pattern: (6, 8) float32, a valid Gamma and a
#: valid frame stack
SECRET = (np.arange(48, dtype=np.float32) * 7 + 12345).reshape(6, 8)
PITCHES = {"pitch_a": "0.2", "pitch_b": "0.2"}

#: the container attacks of the standing suite (the others are about Gamma's values and shape)
SUITE_CASES = (
    "h5-external-storage-store", "h5-external-storage-other-user",
    "h5-external-storage-relative", "h5-external-storage-pitch", "h5-virtual-dataset",
    "h5-virtual-dataset-same-file", "h5-external-link", "h5-external-link-pitch",
    "h5-soft-link-dangling", "h5-group-as-gamma", "h5-huge-chunked-pitch_a",
    "h5-declared-1000^4-gamma", "h5-compressed-64MiB-gamma", "h5-random-bytes", "h5-truncated",
    "h5-magic-then-garbage",
    "npz-zip-bomb-1GiB-gamma", "npz-unsupported-compression", "npz-random-bytes",
    "npz-truncated", "npz-empty-zip", "npz-object-gamma",
    "npy-bad-magic", "npy-version-9", "npy-header-past-eof", "npy-header-v2-4GiB",
    "npy-header-not-a-dict", "npy-header-no-shape", "npy-negative-shape",
    "npy-overflowing-shape", "npy-shape-huge-int", "npy-shape-wraps-to-zero",
    "npy-shape-wraps-to-size", "npy-declared-1000^4", "npy-shape-float", "npy-shape-string",
    "npy-object-dtype", "npy-descr-garbage", "npy-descr-structured", "npy-descr-datetime",
    "npy-fortran-order-string", "npy-truncated", "npy-random-bytes", "npy-empty-header",
    "tif-random-3KB", "tif-little-endian-garbage", "tif-big-endian-garbage", "tif-ifd-past-eof",
    "tif-truncated", "tif-compressed-64MiB-frames",
)


# --- the hostile files ---------------------------------------------------------------------------
def _pitch_members() -> list[Member]:
    return [stored("pitch_a.npy", npy_bytes(np.float64(0.2))),
            stored("pitch_b.npy", npy_bytes(np.float64(0.2)))]


def _container_cases(folder: Path) -> list[HostileFile]:
    """Files whose ``gamma`` would be a valid Gamma and a valid frame stack, but for the
    container."""
    secret = folder / "secret.bin"
    other = folder / "other-user.h5"
    frame_header = "{'descr': '<f4', 'fortran_order': False, 'shape': %s, }"
    F: list[HostileFile] = []

    # zip: a deflated member inflating past the limit (a genuine deflate stream)
    bomb = npy_raw(frame_header % "(8192, 8192)")  # 256 MiB
    F.append(HostileFile("zip-bomb-256MiB", "bomb.npz", build_zip([
        deflate_zeros_member("gamma.npy", bomb, 256 << 20), *_pitch_members()])))

    # zip: declared uncompressed sizes that lie
    member = npy_bytes(SECRET)
    pad = stored("padding.npy", npy_bytes(np.zeros(4096, np.uint8)))
    liar = npy_raw(frame_header % "(64, 8)", member[128:])  # 2048 bytes declared, 192 stored
    F.append(HostileFile("zip-stored-size-lies", "stored-lie.npz", build_zip([
        Member("gamma.npy", liar, zlib.crc32(liar), len(liar) - 192 + 64 * 8 * 4),
        pad, *_pitch_members()])))
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    small = npy_raw(frame_header % "(256, 1024)", bytes(1 << 20))
    raw = c.compress(small[:4096]) + c.flush()  # 4 KiB of it, said to be all 4 MiB
    F.append(HostileFile("zip-deflate-ratio-impossible", "ratio.npz", build_zip([
        Member("gamma.npy", raw, zlib.crc32(small), len(small), method=8),
        *_pitch_members()])))
    F.append(HostileFile("zip-two-gammas", "dup.npz", build_zip([
        stored("gamma.npy", member), stored("gamma", npy_bytes(np.ones((64, 64), np.float32))),
        *_pitch_members()])))
    for method, label in ((12, "bzip2"), (14, "lzma")):
        F.append(HostileFile(f"zip-{label}-member", f"{label}.npz", build_zip([
            Member("gamma.npy", member, zlib.crc32(member), len(member), method=method),
            *_pitch_members()])))
    encrypted = bytearray(build_zip([stored("gamma.npy", member), *_pitch_members()]))
    for sig in (b"PK\x03\x04", b"PK\x01\x02"):  # set the encryption flag of the first member
        at = encrypted.find(sig)
        flag = 6 if sig == b"PK\x03\x04" else 8
        encrypted[at + flag] |= 1
    F.append(HostileFile("zip-encrypted-member", "enc.npz", bytes(encrypted)))
    # the local header declares other sizes than the central directory (a streaming unzip
    # would read other bytes than the ones the directory's checks saw)
    local = bytearray(build_zip([stored("gamma.npy", member), *_pitch_members()]))
    at = local.find(b"PK\x03\x04")
    declared = struct.unpack("<I", local[at + 22:at + 26])[0]
    local[at + 18:at + 26] = struct.pack("<II", declared + 64, declared + 64)
    F.append(HostileFile("zip-local-header-size-lies", "local.npz", bytes(local)))
    cut = build_zip([stored("gamma.npy", member), *_pitch_members()])
    F.append(HostileFile("zip-truncated-member", "cut.npz", build_zip([
        stored("gamma.npy", member[:-40]), *_pitch_members()])))
    F.append(HostileFile("zip-cut-in-the-directory", "cutdir.npz", cut[:-30]))

    # npy headers: absurd or wrapping shapes of a frame-shaped array, object dtype, fortran
    def npy(case: str, header: str, payload: bytes = bytes(64)) -> None:
        F.append(HostileFile(case, f"{case}.npy", npy_raw(header, payload), meta=dict(PITCHES)))

    npy("npy-2d-absurd-shape", frame_header % f"({10**15}, {10**6})")
    npy("npy-2d-shape-wraps", frame_header % f"({2**62 + 4}, 4)")
    npy("npy-2d-more-data-than-declared", frame_header % "(2, 2)", bytes(4096))
    npy("npy-object-2d", "{'descr': '|O', 'fortran_order': False, 'shape': (2, 4), }")
    npy("npy-fortran-order-number", "{'descr': '<f4', 'fortran_order': 2, 'shape': (4, 4), }")
    npy("npy-header-nested", "{'descr': '<f4', 'fortran_order': False, 'shape': "
        + "(" * 1000 + ")" * 1000 + ", }")

    # HDF5: the data kept elsewhere, as storage, link or virtual dataset
    def h5(case: str, build) -> None:
        def with_pitch(f) -> None:
            f.attrs["pitch_a"] = 0.2
            f.attrs["pitch_b"] = 0.2
            build(f)
        F.append(HostileFile(case, f"{case}.h5", h5_of(with_pitch)))

    h5("h5-frames-external-storage", lambda f: f.create_dataset(
        "gamma", shape=SECRET.shape, dtype="<f4", external=[(str(secret), 0, SECRET.nbytes)]))

    def vds(f) -> None:
        layout = h5py.VirtualLayout(shape=SECRET.shape, dtype="f4")
        layout[...] = h5py.VirtualSource(str(other), "gamma", shape=SECRET.shape)
        f.create_virtual_dataset("gamma", layout, fillvalue=0)
    h5("h5-frames-virtual-dataset", vds)
    h5("h5-frames-external-link", lambda f: f.__setitem__(
        "gamma", h5py.ExternalLink(str(other), "/gamma")))

    def unwritten(f) -> None:
        f.create_dataset("gamma", shape=(64, 8), dtype="f4", chunks=(8, 8))[:8] = 1
    h5("h5-frames-unwritten-chunks", unwritten)

    good_h5 = h5_of(lambda f: f.create_dataset("gamma", data=SECRET))
    F.append(HostileFile("h5-frames-truncated", "cut.h5", good_h5[: len(good_h5) - 600]))
    good_tif = tif_of(np.ones((4, 8, 8), np.uint16), photometric="minisblack")
    F.append(HostileFile("tif-cut-in-the-data", "cut.tif", good_tif[:-100]))
    return F


@pytest.fixture(scope="module")
def hostile(tmp_path_factory) -> list[tuple[HostileFile, Path]]:
    """Every hostile file, written to disk, with the other user's files it aims at."""
    folder = tmp_path_factory.mktemp("hostile")
    (folder / "secret.bin").write_bytes(SECRET.tobytes())
    other = folder / "other-user.h5"
    with h5py.File(other, "w") as f:
        f.create_dataset("gamma", data=SECRET)
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.2
    (folder / "other-user.npz").write_bytes(npz_of(gamma=SECRET, pitch_a=np.float64(0.2),
                                                   pitch_b=np.float64(0.2)))
    victims = {"store": str(folder / "secret.bin"), "h5": str(other),
               "h5_shape": ",".join(map(str, SECRET.shape)), "npz": str(folder / "other.npz")}
    good_npz = (folder / "other-user.npz").read_bytes()
    suite = {h.case: h for h in hostile_files(victims, good_npz, other.read_bytes(),
                                              np.random.default_rng(7))}
    missing = set(SUITE_CASES) - set(suite)
    assert not missing, f"attack cases renamed or gone: {missing}"
    out = []
    for h in [suite[c] for c in SUITE_CASES] + _container_cases(folder):
        p = folder / "uploads" / h.case / h.filename
        p.parent.mkdir(parents=True)
        p.write_bytes(h.data)
        out.append((h, p))
    return out


# --- the readers ---------------------------------------------------------------------------------
@contextlib.contextmanager
def deadline(seconds: int) -> Iterator[None]:
    """Fail (instead of hanging the suite) when the block takes more than ``seconds``."""
    def expired(*_) -> None:
        raise AssertionError(f"a reader took more than {seconds} s: it hangs")

    previous = signal.signal(signal.SIGALRM, expired)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _kind(p: Path) -> str:
    return "frames" if p.suffix in (".tif", ".tiff") else "gamma"


def refusal(read: Callable[[], object], error: type[Exception]) -> tuple[bool, str]:
    """``(refused, what happened)``: refused is True only for an ``error`` (the reader's own
    CPIError), whatever else ``read`` does (returns, raises something else, takes too long)."""
    try:
        with deadline(SECONDS):
            read()
    except error as exc:
        return True, str(exc)
    except Exception as exc:  # noqa: BLE001 - any other exception is the failure reported
        return False, f"{type(exc).__name__}: {exc}"
    return False, "accepted"


def dataset_refusals(h: HostileFile, p: Path) -> list[tuple[bool, str]]:
    """What the dataset readers answered: the service's registration check and the loader
    (eager and, for HDF5, lazy), each with the service's limit."""
    ext, kind = p.suffix, _kind(p)
    readers = [lambda: inspect(p, ext, kind, check_metadata(ext, kind, h.meta),
                               max_data_bytes=LIMIT)]
    if ext in (".npz", ".h5"):
        readers.append(lambda: load_dataset(p, max_bytes=LIMIT))
    if ext == ".h5":
        readers.append(lambda: load_dataset(p, max_bytes=LIMIT, lazy=True))
    return [refusal(read, DatasetError) for read in readers]


def read_all_frames(spec: str) -> None:
    """Open a frame stack and read every frame, a chunk at a time (what a correlation does)."""
    src = open_frames(spec, max_bytes=LIMIT)
    try:
        step = max(1, (4 << 20) // max(1, src.frame_bytes))
        for k in range(0, src.n_frames, step):
            stop = min(src.n_frames, k + step)
            src.read(k, stop)
            src.release(k, stop)
    finally:
        src.close()


def frame_spec(h: HostileFile, p: Path) -> str:
    """The frame file spec an attacker would name: the hostile member of a container."""
    if p.suffix in (".npz", ".h5"):
        return f"{p}::{'pitch_a' if 'pitch' in h.case else 'gamma'}"
    return str(p)


def test_the_suite_covers_every_container(hostile):
    kinds = {p.suffix for _, p in hostile}
    assert kinds == {".npz", ".npy", ".h5", ".tif"}
    assert len(hostile) >= 70


def test_dataset_readers_refuse_every_hostile_file(hostile):
    bad = [f"{h.case}: {what}" for h, p in hostile
           for refused, what in dataset_refusals(h, p) if not refused]
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("case", [c for c in SUITE_CASES if c.startswith(("h5-", "npz-"))]
                         + ["zip-bomb-256MiB", "zip-stored-size-lies",
                            "zip-deflate-ratio-impossible", "zip-two-gammas", "zip-bzip2-member",
                            "zip-lzma-member", "zip-encrypted-member", "zip-truncated-member",
                            "zip-cut-in-the-directory", "zip-local-header-size-lies",
                            "h5-frames-external-storage",
                            "h5-frames-virtual-dataset", "h5-frames-external-link",
                            "h5-frames-unwritten-chunks", "h5-frames-truncated"])
def test_frame_sources_refuse_hostile_containers(hostile, case):
    h, p = next((h, p) for h, p in hostile if h.case == case)
    spec = frame_spec(h, p)
    refused, what = refusal(lambda: read_all_frames(spec), FramesError)
    assert refused, what


@pytest.mark.parametrize("suffix", [".npy", ".tif"])
def test_frame_sources_refuse_hostile_files(hostile, suffix):
    bad = []
    for h, p in hostile:
        if p.suffix == suffix:
            spec = frame_spec(h, p)
            refused, what = refusal(lambda spec=spec: read_all_frames(spec), FramesError)
            if not refused:
                bad.append(f"{h.case}: {what}")
    assert not bad, "\n".join(bad)


def test_both_readers_name_the_same_container_fault(hostile):
    """The refusal comes from the shared checks: the dataset and the frame readers give the
    same reason for the same file."""
    words = {"h5-frames-external-storage": "external", "h5-frames-virtual-dataset": "virtual",
             "h5-frames-external-link": "link", "zip-stored-size-lies": "stored uncompressed",
             "zip-deflate-ratio-impossible": "impossible", "zip-bzip2-member": "compression",
             "zip-encrypted-member": "encrypted", "zip-bomb-256MiB": "allowed",
             "npy-2d-absurd-shape": "truncated", "h5-frames-unwritten-chunks": "chunks"}
    by_case = {h.case: (h, p) for h, p in hostile}
    for case, word in words.items():
        h, p = by_case[case]
        spec = frame_spec(h, p)
        answers = [*dataset_refusals(h, p),
                   refusal(lambda spec=spec: read_all_frames(spec), FramesError)]
        for refused, what in answers:
            assert refused and word in what, (case, what)


def test_a_good_file_still_reads(tmp_path):
    """The checks refuse containers, not data: the same Gamma, well stored, reads everywhere."""
    (tmp_path / "g.npz").write_bytes(npz_of(gamma=SECRET, pitch_a=np.float64(0.2),
                                            pitch_b=np.float64(0.2)))
    (tmp_path / "g.h5").write_bytes(h5_of(lambda f: (f.create_dataset("gamma", data=SECRET),
                                                     f.attrs.create("pitch_a", 0.2),
                                                     f.attrs.create("pitch_b", 0.2))))
    for name in ("g.npz", "g.h5"):
        p = tmp_path / name
        np.testing.assert_array_equal(load_dataset(p, max_bytes=LIMIT).gamma, SECRET)
        with open_frames(f"{p}::gamma", max_bytes=LIMIT) as src:
            np.testing.assert_array_equal(src.read(0, src.n_frames), SECRET)
        with pytest.raises(FramesError, match="allowed"):
            open_frames(f"{p}::gamma", max_bytes=SECRET.nbytes - 1)
