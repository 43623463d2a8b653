"""Hostile dataset files: validation (``cpi_cl.files.dataset_files.inspect``) and the library's
loaders
never read outside the file, never allocate more than the headers declare (and the limit allows),
and answer every bad file with a DatasetError; through the real service such uploads are 422
problems, a restart stays clean, and a refocus job never returns another file's bytes.

Each file is built for real (h5py, zipfile, tifffile, numpy), as an attacker with a valid token
would build it."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import os
import subprocess
import sys
import zipfile
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
import requests
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.lib import format as npf

from cpi_cl.clients.client import Client
from cpi_cl.errors import CPIError, DatasetError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.files.dataset_files import inspect, load_frames, load_gamma
from tests.server_fixtures import ROOT, auth, service_session

PITCHES = {"pitch_a": [0.2], "pitch_b": [0.2]}
#: a recognisable float32 pattern: the "other user's" bytes that must never come back
SECRET = (np.arange(64, dtype=np.float32) * 7 + 12345).reshape(8, 8)


def _secret(folder: Path) -> Path:
    p = folder / "other-users-secret.bin"
    p.write_bytes(SECRET.tobytes())
    return p


def _h5(path: Path, build, pitches: bool = True) -> Path:
    with h5py.File(path, "w") as f:
        if pitches:
            f.attrs["pitch_a"] = 0.2
            f.attrs["pitch_b"] = 0.2
        build(f)
    return path


def _refused(path: Path, ext: str = ".h5", kind: str = "gamma", extra: dict | None = None,
             **kw) -> str:
    with pytest.raises(DatasetError) as e:
        inspect(path, ext, kind, {} if extra is None else extra, **kw)
    return str(e.value)


def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def _npz(path: Path, members: dict[str, bytes], compression=zipfile.ZIP_STORED) -> Path:
    with zipfile.ZipFile(path, "w", compression) as z:
        for name, data in members.items():
            z.writestr(name, data)
    return path


def _good_npz_members(n: int = 4) -> dict[str, bytes]:
    return {"gamma.npy": _npy_bytes(np.ones((n, n, n, n), np.float32)),
            "pitch_a.npy": _npy_bytes(np.float64(0.2)),
            "pitch_b.npy": _npy_bytes(np.float64(0.2))}


# --- finding 1: nothing outside the file ---------------------------------------------------------
def test_external_storage_is_refused_and_never_returns_the_other_files_bytes(tmp_path):
    secret = _secret(tmp_path)
    p = _h5(tmp_path / "ext.h5", lambda f: f.create_dataset(
        "gamma", shape=(8, 8), dtype=np.float32, external=[(str(secret), 0, SECRET.nbytes)]))
    with h5py.File(p) as f:  # the attack works at the HDF5 level: the bytes are the secret's
        np.testing.assert_array_equal(f["gamma"][()], SECRET)
    assert "external" in _refused(p)
    with pytest.raises(DatasetError, match="external"):
        load_dataset(p)
    # a worker given a record validated earlier (by older code) still refuses to follow it
    info = {"format": ".h5", "kind": "gamma", "shape": [8, 8], "dtype": "float32",
            "pitch_a": [0.2], "pitch_b": [0.2]}
    with pytest.raises(DatasetError) as e:
        load_gamma(p, info)
    assert str(tmp_path) not in str(e.value)


def test_external_storage_of_a_small_member_is_refused(tmp_path):
    secret = _secret(tmp_path)

    def build(f):
        f["gamma"] = np.ones((4, 4), np.float32)
        del f.attrs["pitch_a"]
        f.create_dataset("pitch_a", shape=(1,), dtype=np.float32, external=[(str(secret), 0, 4)])

    p = _h5(tmp_path / "ext-pitch.h5", build)
    assert "external" in _refused(p)
    with pytest.raises(DatasetError, match="external"):
        load_dataset(p)


def test_a_virtual_dataset_over_another_file_is_refused(tmp_path):
    src = tmp_path / "other.h5"
    with h5py.File(src, "w") as g:
        g["x"] = SECRET

    def build(f):
        layout = h5py.VirtualLayout((8, 8), np.float32)
        layout[:] = h5py.VirtualSource(str(src), "x", (8, 8))
        f.create_virtual_dataset("gamma", layout)

    p = _h5(tmp_path / "vds.h5", build)
    assert "virtual" in _refused(p)
    with pytest.raises(DatasetError, match="virtual"):
        load_dataset(p)


@pytest.mark.parametrize("member", ["gamma", "pitch_a"])
@pytest.mark.parametrize("link", ["external", "soft"])
def test_links_are_not_followed(tmp_path, member, link):
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as g:
        g["gamma"] = SECRET
        g["pitch_a"] = np.float64(0.2)

    def build(f):
        if member == "pitch_a":
            f["gamma"] = np.ones((4, 4), np.float32)
            del f.attrs["pitch_a"]
        else:
            f["real"] = SECRET
        if link == "external":
            f[member] = h5py.ExternalLink(str(other), member)
        else:
            f["stored"] = np.float64(0.2)
            f[member] = h5py.SoftLink("/real" if member == "gamma" else "/stored")

    p = _h5(tmp_path / f"{link}-{member}.h5", build)
    assert "link" in _refused(p)
    with pytest.raises(DatasetError, match="link"):
        load_dataset(p)


@pytest.mark.parametrize("member", ["gamma", "pitch_a", "offset_b"])
def test_an_object_of_the_wrong_type_is_a_dataset_error(tmp_path, member):
    def build(f):
        if member != "gamma":
            f["gamma"] = np.ones((4, 4), np.float32)
        f.create_group(member)

    p = _h5(tmp_path / f"group-{member}.h5", build)
    assert "not a dataset" in _refused(p)
    with pytest.raises(DatasetError, match="not a dataset"):
        load_dataset(p)


@pytest.mark.parametrize("dtype", [
    np.dtype([("re", "f4"), ("im", "f4")]), h5py.vlen_dtype(np.float32),
    h5py.string_dtype(), np.dtype(bool), np.dtype(np.complex64),
    h5py.enum_dtype({"a": 0, "b": 1}, basetype="i1")], ids=str)
@pytest.mark.parametrize("member", ["gamma", "pitch_a"])
def test_non_numeric_types_are_refused(tmp_path, dtype, member):
    def build(f):
        shape = (4, 4) if member == "gamma" else (1,)
        if member != "gamma":
            f["gamma"] = np.ones((4, 4), np.float32)
            del f.attrs["pitch_a"]
        f.create_dataset(member, shape=shape, dtype=dtype)

    p = _h5(tmp_path / "types.h5", build)
    _refused(p)
    with pytest.raises(DatasetError):
        load_dataset(p)


def test_a_non_numeric_pitch_attribute_is_refused(tmp_path):
    def build(f):
        f["gamma"] = np.ones((4, 4), np.float32)
        f.attrs["pitch_a"] = "0.2"

    _refused(_h5(tmp_path / "str-attr.h5", build))
    _refused(_h5(tmp_path / "big-attr.h5", lambda f: (
        f.create_dataset("gamma", data=np.ones((4, 4), np.float32)),
        f.attrs.__setitem__("pitch_b", np.full(3, 0.2)))))


# --- finding 4: declared sizes checked before reading --------------------------------------------
def _bombs(folder: Path) -> dict[str, tuple[Path, str, dict]]:
    """Small files declaring huge arrays (path, ext, extra metadata)."""
    out = {}

    def big_pitch(f):  # the 2 KB file with a 2 GiB chunked pitch_a
        f["gamma"] = np.ones((4, 4), np.float32)
        del f.attrs["pitch_a"]
        f.create_dataset("pitch_a", shape=(1 << 29,), dtype=np.float32, chunks=(1 << 28,),
                         compression="gzip")

    out["h5-pitch"] = (_h5(folder / "big-pitch.h5", big_pitch), ".h5", {})
    for name, chunks in (("h5-many-chunks", (1, 1, 100, 1000)), ("h5-few-chunks", (10,) * 4)):
        out[name] = (_h5(folder / f"{name}.h5", lambda f, c=chunks: f.create_dataset(
            "gamma", shape=(1000,) * 4, dtype=np.float32, chunks=c, compression="gzip")),
            ".h5", {})
    out["h5-contiguous"] = (_h5(folder / "unstored.h5", lambda f: f.create_dataset(
        "gamma", shape=(1000,) * 4, dtype=np.float32)), ".h5", {})
    npy = _npy_bytes(np.zeros((2, 2), np.float32)).replace(b"(2, 2)", b"(1000, 1000, 1000, 1000)")
    (folder / "big.npy").write_bytes(npy)
    out["npy"] = (folder / "big.npy", ".npy", PITCHES)
    members = _good_npz_members()
    members["gamma.npy"] = npy
    out["npz-header"] = (_npz(folder / "big-header.npz", members), ".npz", {})
    return out


def test_declared_bombs_are_refused_without_allocating(tmp_path):
    """In a child process, so that its peak memory is its own: every bomb is a DatasetError,
    and the peak stays far below the 2 GiB the issue's file made the server allocate."""
    names = list(_bombs(tmp_path))
    code = (
        "import json, resource, sys\n"
        "from pathlib import Path\n"
        "from tests.test_attack_datasets import _bombs\n"
        "from cpi_cl.files.dataset_files import inspect\n"
        "from cpi_cl.files.dataset import load_dataset\n"
        "from cpi_cl.errors import DatasetError\n"
        "out = {}\n"
        "for name, (p, ext, extra) in _bombs(Path(sys.argv[1])).items():\n"
        "    got = []\n"
        "    calls = [lambda: inspect(p, ext, 'gamma', extra)]\n"
        "    if ext != '.npy':  # load_dataset reads .npz and HDF5\n"
        "        calls.append(lambda: load_dataset(p))\n"
        "    for call in calls:\n"
        "        try:\n"
        "            call(); got.append('accepted')\n"
        "        except DatasetError as exc:\n"
        "            got.append('DatasetError: ' + str(exc))\n"
        "    out[name] = got\n"
        "out['maxrss_kib'] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss\n"
        "print(json.dumps(out))\n")
    (tmp_path / "child").mkdir()
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path / "child")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 0, r.stderr[-3000:]
    out = json.loads(r.stdout.strip().splitlines()[-1])
    for name in names:
        assert out[name] and all(r.startswith("DatasetError") for r in out[name]), (name, out)
    assert out["maxrss_kib"] < 400 * 1024, out["maxrss_kib"]


def _deflate_bomb_npz(path: Path, shape: tuple[int, ...]) -> Path:
    """A small npz whose gamma inflates ~1000-fold (honest headers: deflate really does that;
    the issue's was 1 MB for 1 GiB)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("gamma.npy", "w", force_zip64=True) as fh:
            npf.write_array_header_1_0(fh, {"shape": shape, "fortran_order": False,
                                            "descr": "<f4"})
            zero = bytes(1 << 24)
            for _ in range(int(np.prod(shape)) * 4 // len(zero)):
                fh.write(zero)
        for k in ("pitch_a", "pitch_b"):
            z.writestr(f"{k}.npy", _npy_bytes(np.float64(0.2)))
    return path


def test_the_uncompressed_size_is_reported_and_limited(tmp_path):
    p = _deflate_bomb_npz(tmp_path / "bomb.npz", shape=(128, 128, 64, 64))
    assert p.stat().st_size < 1 << 20
    info = inspect(p, ".npz", "gamma", {})
    assert info["data_bytes"] == 256 << 20 and info["shape"] == [128, 128, 64, 64]
    assert "allowed" in _refused(p, ".npz", max_data_bytes=(256 << 20) - 1)
    with pytest.raises(DatasetError, match="allowed"):  # the worker's limit, before allocating
        load_dataset(p, max_bytes=128 << 20)
    with pytest.raises(DatasetError, match="allowed"):
        load_gamma(p, {**info, "data_bytes": 1 << 20})


@pytest.mark.parametrize("ext", [".npy", ".npz", ".h5", ".tif"])
def test_data_bytes_of_every_format(tmp_path, ext):
    kind = "frames" if ext == ".tif" else "gamma"
    arr = np.ones((3, 5, 7), np.uint16) if kind == "frames" else np.ones((4, 3, 4, 3), "<f8")
    p = tmp_path / f"d{ext}"
    extra = dict(PITCHES) if ext == ".npy" else {}
    if ext == ".npy":
        np.save(p, arr)
    elif ext == ".npz":
        np.savez_compressed(p, gamma=arr, pitch_a=0.2, pitch_b=[0.2, 0.3])
    elif ext == ".h5":
        _h5(p, lambda f: f.create_dataset("gamma", data=arr, chunks=(2, 3, 2, 3),
                                          compression="gzip", shuffle=True, fletcher32=True))
    else:
        tifffile.imwrite(p, arr, photometric="minisblack")
    info = inspect(p, ext, kind, extra)
    assert info["data_bytes"] == arr.nbytes and info["shape"] == list(arr.shape)
    assert info["dtype"] == str(arr.dtype)
    assert "allowed" in _refused(p, ext, kind, extra, max_data_bytes=arr.nbytes - 1)
    assert inspect(p, ext, kind, extra, max_data_bytes=arr.nbytes)["data_bytes"] == arr.nbytes
    got = load_frames(p, info) if kind == "frames" else load_gamma(p, info).gamma
    np.testing.assert_array_equal(np.asarray(got), arr.astype(got.dtype))


def test_npz_directory_tricks(tmp_path):
    good = _good_npz_members()
    # two gammas: numpy would read "gamma" (no suffix) while a check looked at "gamma.npy"
    dup = {**good, "gamma": _npy_bytes(np.ones((64, 64), np.float32))}
    assert "two members" in _refused(_npz(tmp_path / "dup.npz", dup), ".npz")
    with pytest.raises(DatasetError, match="two members"):
        load_dataset(tmp_path / "dup.npz")
    lying = {**good, "gamma.npy": good["gamma.npy"].replace(b"(4, 4, 4, 4)", b"(4, 4, 4, 5)")}
    assert "declares" in _refused(_npz(tmp_path / "lying.npz", lying), ".npz")
    for comp in (zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA):
        assert "compression" in _refused(_npz(tmp_path / f"c{comp}.npz", good, comp), ".npz")
    # the zip's central directory declares more bytes than deflate can make of the member
    p = _npz(tmp_path / "ratio.npz", good, zipfile.ZIP_DEFLATED)
    raw = bytearray(p.read_bytes())
    cd = raw.find(b"PK\x01\x02")  # first central entry: gamma.npy
    raw[cd + 24:cd + 28] = (1 << 31).to_bytes(4, "little")  # uncompressed size
    p.write_bytes(bytes(raw))
    assert "impossible" in _refused(p, ".npz")
    raw[cd + 20:cd + 24] = (1 << 30).to_bytes(4, "little")  # compressed size: past the end
    p.write_bytes(bytes(raw))
    assert "past the end" in _refused(p, ".npz")
    with pytest.raises(DatasetError, match="past the end"):
        load_dataset(p)
    many = {f"m{i}.npy": b"" for i in range(5000)}
    assert "members" in _refused(_npz(tmp_path / "many.npz", {**good, **many}), ".npz")
    big_pitch = {**good, "pitch_a.npy": _npy_bytes(np.zeros(3))}
    assert "pair" in _refused(_npz(tmp_path / "pitch3.npz", big_pitch), ".npz")


def test_an_hdf5_chunk_that_inflates_past_its_size_is_refused(tmp_path):
    def build(f):
        f.create_dataset("gamma", shape=(128, 128), dtype=np.float32, chunks=(128, 128),
                         compression="gzip", data=np.ones((128, 128), np.float32))

    p = _h5(tmp_path / "chunk-bomb.h5", build)
    assert inspect(p, ".h5", "gamma", {})["data_bytes"] == 128 * 128 * 4
    bomb = zlib.compress(bytes(64 << 20), 9)  # 64 MiB of zeros in ~64 KB: fits the 64 KiB chunk
    assert len(bomb) <= 128 * 128 * 4
    with h5py.File(p, "r+") as f:
        f["gamma"].id.write_direct_chunk((0, 0), bomb)
    assert "inflates" in _refused(p)


def test_chunks_outside_the_file_or_missing_are_refused(tmp_path):
    def build(f):
        g = f.create_dataset("gamma", shape=(8, 8), dtype=np.float32, chunks=(4, 4))
        g[:4, :4] = 1  # three of four chunks never written: read as fill value
    assert "chunks" in _refused(_h5(tmp_path / "sparse.h5", build))
    cut = tmp_path / "cut.h5"
    full = _h5(tmp_path / "full.h5", lambda f: f.create_dataset(
        "gamma", data=np.random.default_rng(1).random((64, 64), np.float32), chunks=(32, 32)))
    with h5py.File(full) as f:
        last = max(f["gamma"].id.get_chunk_info(i).byte_offset for i in range(4))
    cut.write_bytes(full.read_bytes()[:last + 10])
    _refused(cut)


# --- finding 2 (part): every exception is a DatasetError ----------------------------------------
@pytest.mark.parametrize("ext,kind", [(".tif", "frames"), (".tiff", "frames"), (".h5", "gamma"),
                                      (".npz", "gamma"), (".npy", "gamma"), (".npy", "frames")])
def test_random_bytes_are_a_dataset_error(tmp_path, ext, kind):
    rng = np.random.default_rng(3)
    p = tmp_path / f"x{ext}"
    for n in (0, 1, 8, 3000):
        p.write_bytes(rng.bytes(n))
        _refused(p, ext, kind, PITCHES if ext == ".npy" else {})
    p.write_bytes(b"II*\x00" + rng.bytes(3000))  # a TIFF magic, then garbage
    _refused(p, ext, kind, PITCHES if ext == ".npy" else {})


def test_compressed_tiff_frames_are_refused(tmp_path):
    p = tmp_path / "z.tif"
    tifffile.imwrite(p, np.zeros((4, 16, 16), np.uint16), compression="zlib",
                     photometric="minisblack")
    assert "uncompressed" in _refused(p, ".tif", "frames")


def test_errors_do_not_name_the_servers_folders(tmp_path):
    p = tmp_path / "nested" / "folder" / "data.h5"
    p.parent.mkdir(parents=True)
    p.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(200))
    assert str(p.parent) not in _refused(p)
    info = {"format": ".h5", "kind": "gamma", "shape": [4, 4], "dtype": "float32"}
    with pytest.raises(DatasetError) as e:
        load_gamma(p, info)
    assert str(p.parent) not in str(e.value)


# --- property-based fuzzing of each reader -------------------------------------------------------
def _valid_files() -> dict[str, tuple[bytes, str, str, dict]]:
    """The bytes of one small valid file per reader: (bytes, ext, kind, extra)."""
    import tempfile

    rng = np.random.default_rng(0)
    g = rng.random((3, 4, 3, 4), np.float32) + 0.5
    out = {}
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        np.savez(d / "a.npz", gamma=g, pitch_a=np.array([0.2, 0.3]), pitch_b=0.2,
                 offset_a=np.zeros(2))
        np.savez_compressed(d / "b.npz", gamma=g, pitch_a=0.2, pitch_b=0.2)
        _h5(d / "c.h5", lambda f: (f.create_dataset("gamma", data=g),
                                   f.create_dataset("offset_a", data=np.zeros(2))))
        _h5(d / "d.h5", lambda f: f.create_dataset("gamma", data=g, chunks=(3, 2, 3, 2),
                                                   compression="gzip", shuffle=True))
        tifffile.imwrite(d / "e.tif", (rng.random((5, 6, 7)) * 1000).astype(np.uint16),
                         photometric="minisblack")
        np.save(d / "f.npy", g)
        for name, ext, kind, extra in (("a.npz", ".npz", "gamma", {}),
                                       ("b.npz", ".npz", "gamma", {}),
                                       ("c.h5", ".h5", "gamma", {}), ("d.h5", ".h5", "gamma", {}),
                                       ("e.tif", ".tif", "frames", {}),
                                       ("f.npy", ".npy", "gamma", PITCHES)):
            out[name] = ((d / name).read_bytes(), ext, kind, extra)
    return out


VALID = _valid_files()


def _consistent(info: dict, ext: str, kind: str) -> None:
    assert info["format"] == ext and info["kind"] == kind
    shape = info["shape"]
    assert all(isinstance(s, int) and s > 0 for s in shape)
    assert len(shape) == (3 if kind == "frames" else len(shape)) and len(shape) in (2, 3, 4)
    dtype = np.dtype(info["dtype"])
    assert dtype.kind in "iuf"
    assert info["data_bytes"] == int(np.prod(shape, dtype=object)) * dtype.itemsize
    if kind == "gamma":
        assert min(info["pitch_a"]) > 0 and min(info["pitch_b"]) > 0


@pytest.mark.parametrize("name", sorted(VALID))
def test_fuzzed_files_are_refused_or_consistent(tmp_path_factory, name):
    data, ext, kind, extra = VALID[name]
    path = tmp_path_factory.mktemp("fuzz") / f"f{ext}"
    assert inspect(_write(path, data), ext, kind, extra)["data_bytes"] > 0
    positions = st.integers(0, len(data) - 1)
    mutation = st.lists(st.tuples(positions, st.integers(0, 255)), min_size=1, max_size=8)

    @settings(max_examples=150, deadline=None, derandomize=True, database=None,
              suppress_health_check=list(HealthCheck))
    @given(mutation, st.one_of(st.none(), positions), st.booleans())
    def run(changes, cut, header_only):
        raw = bytearray(data)
        for pos, value in changes:
            # half the examples hit the first 512 bytes, where the headers live
            raw[pos % 512 if header_only else pos] = value
        if cut is not None:
            raw = raw[:cut]
        try:
            info = inspect(_write(path, bytes(raw)), ext, kind, extra, max_data_bytes=1 << 20)
        except DatasetError:
            return
        _consistent(info, ext, kind)
        assert info["data_bytes"] <= 1 << 20
        # what a worker then reads: the validated array, or a DatasetError (corrupt data)
        try:
            got = load_frames(path, info) if kind == "frames" else load_gamma(path, info).gamma
        except DatasetError:
            return
        assert list(got.shape) == info["shape"]

    run()


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


# --- through the real service ---------------------------------------------------------------------
TUS = {"Tus-Resumable": "1.0.0"}


def _upload(url: str, tok: str, filename: str, payload: bytes) -> tuple[str, requests.Response]:
    meta = f"filename {base64.b64encode(filename.encode()).decode()}"
    r = requests.post(f"{url}/uploads", headers={**TUS, **auth(tok), "Upload-Length":
                                                 str(len(payload)), "Upload-Metadata": meta},
                      timeout=60)
    assert r.status_code == 201, r.text
    loc = r.headers["location"]
    p = requests.patch(loc, data=payload, timeout=120, headers={
        **TUS, **auth(tok), "Upload-Offset": "0",
        "Content-Type": "application/offset+octet-stream"})
    return loc.rsplit("/", 1)[1], p


SERVICE_LIMIT = 128 << 20  #: --max-dataset-bytes of the test service


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    with service_session(tmp_path_factory, "attack-datasets", "mallory",
                         "--max-dataset-bytes", str(SERVICE_LIMIT)) as env:
        yield env


def _explicit_job(url: str, tok: str, dataset: str, interpolation: str) -> dict:
    """The issue's job: identity refocusing that returns Gamma's bytes as the image."""
    c = Client(url, tok)
    job = c.submit(dataset, optics={"model": "explicit", "alpha": [1.0], "beta": [0.0]},
                   transform=[0.0, 1.0], interpolation=interpolation, correction=False)
    with contextlib.suppress(CPIError):  # a failed job: its status says why
        c.wait(job, progress=False, poll=0.1, timeout=180)
    return c.status(job)


def test_hostile_uploads_are_422_and_the_server_restarts_cleanly(service):
    srv, tok, base = service["srv"], service["tok"], service["base"]
    secret = _secret(base)
    files = {
        "ext.h5": _h5(base / "u-ext.h5", lambda f: f.create_dataset(
            "gamma", shape=(8, 8), dtype=np.float32, external=[(str(secret), 0, SECRET.nbytes)])),
        "group.h5": _h5(base / "u-group.h5", lambda f: (
            f.create_dataset("gamma", data=np.ones((4, 4), np.float32)),
            f.attrs.__delitem__("pitch_a"), f.create_group("pitch_a"))),
        "pitch.h5": _bombs(base)["h5-pitch"][0],
    }
    (base / "x.tif").write_bytes(np.random.default_rng(5).bytes(3000))
    files["x.tif"] = base / "x.tif"
    refused = []
    for name, path in files.items():
        uid, r = _upload(srv.url, tok, name, path.read_bytes())
        refused.append(uid)
        assert r.status_code == 422, (name, r.status_code, r.text)
        body = r.json()
        assert body["type"].endswith("invalid-dataset"), body
        assert str(srv.data_dir) not in body["detail"] and str(secret) not in body["detail"]
        got = requests.get(f"{srv.url}/datasets/{uid}", headers=auth(tok), timeout=30)
        assert got.status_code == 404, (name, got.text)
    srv.restart()  # start-up recovery finds no upload left half-finished
    listed = requests.get(f"{srv.url}/datasets", headers=auth(tok), timeout=30).json()
    assert not {d["id"] for d in listed["datasets"]} & set(refused)
    for uid in refused:  # and each upload is closed (rejected), not left for the next start
        assert requests.head(f"{srv.url}/uploads/{uid}", headers={**TUS, **auth(tok)},
                             timeout=30).status_code in (404, 410)


def test_a_small_upload_declaring_a_large_gamma_is_refused_by_the_limit(service):
    srv, tok, base = service["srv"], service["tok"], service["base"]
    bomb = _deflate_bomb_npz(base / "bomb.npz", shape=(128, 128, 64, 64))  # 256 MiB in ~260 kB
    assert bomb.stat().st_size < 1 << 20
    uid, r = _upload(srv.url, tok, "bomb.npz", bomb.read_bytes())
    assert r.status_code == 422, r.text
    assert r.json()["type"].endswith("invalid-dataset") and "allowed" in r.json()["detail"]
    assert requests.get(f"{srv.url}/datasets/{uid}", headers=auth(tok),
                        timeout=30).status_code == 404


def test_a_refocus_job_never_returns_another_files_bytes(service):
    """An honest .h5 is registered and refocused (the control: the job works and returns
    Gamma's bytes); then its stored file is swapped for one whose gamma uses external storage
    over another file, as a record validated by older code would be. The worker refuses it."""
    srv, tok, base = service["srv"], service["tok"], service["base"]
    honest = _h5(base / "honest.h5", lambda f: f.create_dataset("gamma", data=np.ones((8, 8),
                                                                                      np.float32)))
    uid, r = _upload(srv.url, tok, "honest.h5", honest.read_bytes())
    assert r.status_code == 204, r.text
    control = _explicit_job(srv.url, tok, uid, "linear")
    assert control["status"] == "successful", control
    stored = srv.data_dir / "datasets" / uid / "data.h5"
    assert stored.is_file()
    secret = _secret(base)
    evil = _h5(base / "evil.h5", lambda f: f.create_dataset(
        "gamma", shape=(8, 8), dtype=np.float32, external=[(str(secret), 0, SECRET.nbytes)]))
    os.replace(evil, stored)
    st_ = _explicit_job(srv.url, tok, uid, "nearest")
    assert st_["status"] == "failed", st_
    message = json.dumps(st_)
    assert "external" in message
    assert str(srv.data_dir) not in message and str(secret) not in message
    res = requests.get(f"{srv.url}/jobs/{st_['jobID']}/results/stack.npz", headers=auth(tok),
                       timeout=30)
    assert res.status_code >= 400
    assert SECRET.tobytes()[:64] not in res.content


def _zarr_zip(path: Path, gamma: np.ndarray, chunks, codecs=None, extra=None) -> Path:
    """A Zarr v3 group in a zip built member by member (as an attacker would), pitches as
    group attributes; ``codecs`` replaces the array's codec list, ``extra`` adds members."""
    meta = {"zarr_format": 3, "node_type": "array", "shape": list(gamma.shape),
            "data_type": "float32", "fill_value": 0.0,
            "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": list(chunks)}},
            "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
            "codecs": codecs or [{"name": "bytes", "configuration": {"endian": "little"}}]}
    group = {"zarr_format": 3, "node_type": "group", "attributes": {"pitch_a": 0.2,
                                                                    "pitch_b": 0.2}}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("zarr.json", json.dumps(group))
        z.writestr("gamma/zarr.json", json.dumps(meta))
        grid = [-(-s // c) for s, c in zip(gamma.shape, chunks, strict=True)]
        for idx in np.ndindex(*grid):
            block = np.zeros(chunks, np.float32)
            sl = tuple(slice(i * c, min((i + 1) * c, s))
                       for i, c, s in zip(idx, chunks, gamma.shape, strict=True))
            part = gamma[sl]
            block[tuple(slice(0, p) for p in part.shape)] = part
            z.writestr("gamma/c/" + "/".join(map(str, idx)), block.tobytes())
        for name, data in (extra or {}).items():
            z.writestr(name, data)
    return path


def test_zarr_zip_uploads_are_validated_and_refocused(service):
    """A Zarr v3 group as a zip is a dataset the service accepts and refocuses (lazily read by
    the worker); hostile ones (unsafe codec, huge declared chunk, a missing chunk, two members
    of one name) are 422 problems."""
    srv, tok, base = service["srv"], service["tok"], service["base"]
    g = np.ones((8, 8), np.float32)
    ok = _zarr_zip(base / "ok.zarr.zip", g, (4, 8))
    uid, r = _upload(srv.url, tok, "gamma.zarr.zip", ok.read_bytes())
    assert r.status_code == 204, r.text
    st_ = _explicit_job(srv.url, tok, uid, "linear")
    assert st_["status"] == "successful", st_
    blosc = [{"name": "bytes", "configuration": {"endian": "little"}},
             {"name": "blosc", "configuration": {"cname": "lz4"}}]
    hostile = {
        "codec": _zarr_zip(base / "codec.zip", g, (8, 8), codecs=blosc),
        "duplicate": _zarr_zip(base / "dup.zip", g, (8, 8)),
        "missing": _zarr_zip(base / "missing.zip", g, (4, 8)),
        "chunk": base / "chunk.zip",
    }
    huge = {"zarr_format": 3, "node_type": "array", "shape": [8, 8], "data_type": "float32",
            "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [1 << 15,
                                                                                1 << 15]}},
            "chunk_key_encoding": {"name": "default"}, "fill_value": 0.0,
            "codecs": [{"name": "bytes"}]}  # one 4 GiB chunk declared in a few bytes
    with zipfile.ZipFile(hostile["chunk"], "w") as z:
        z.writestr("zarr.json", json.dumps({"zarr_format": 3, "node_type": "group",
                                            "attributes": {"pitch_a": 1, "pitch_b": 1}}))
        z.writestr("gamma/zarr.json", json.dumps(huge))
        z.writestr("gamma/c/0/0", b"")
    with zipfile.ZipFile(hostile["duplicate"], "a") as z, pytest.warns(UserWarning):
        z.writestr("gamma/zarr.json", json.dumps(huge))  # a second declaration
    with zipfile.ZipFile(hostile["missing"]) as z:
        members = {i.filename: z.read(i) for i in z.infolist() if i.filename != "gamma/c/1/0"}
    with zipfile.ZipFile(hostile["missing"], "w") as z:
        for k, v in members.items():
            z.writestr(k, v)
    for name, path in hostile.items():
        uid, r = _upload(srv.url, tok, f"{name}.zarr.zip", path.read_bytes())
        assert r.status_code == 422, (name, r.status_code, r.text)
        assert r.json()["type"].endswith("invalid-dataset"), r.json()
        assert str(srv.data_dir) not in r.json()["detail"]
