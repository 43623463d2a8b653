"""Lazy chunked Gamma (contract C1): HDF5 and Zarr v3 read slab by slab give exactly the eager
Gamma and its sha256; hostile chunked files (external storage, links, virtual datasets, symbolic
links and keys out of a Zarr store, unsafe codecs, huge declared chunks, missing or inflating
chunks) are DatasetErrors, before anything large is allocated."""

from __future__ import annotations

import json
import os
import pickle
import zipfile
import zlib
from pathlib import Path

import h5py
import numpy as np
import pytest
import zarr
import zarr.storage

from cpi_cl.errors import DatasetError
from cpi_cl.files.chunked import ChunkedGamma, open_gamma
from cpi_cl.files.dataset import load_dataset
from cpi_cl.files.dataset_files import inspect, load_gamma
from cpi_cl.system.hashing import array_sha256

SECRET = (np.arange(64, dtype=np.float32) * 7 + 12345).reshape(8, 8)


def _gamma(rng, shape=(5, 4, 3, 6)) -> np.ndarray:
    return rng.standard_normal(shape).astype(np.float32)


def _h5(path: Path, gamma: np.ndarray, **kw) -> Path:
    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=gamma, **kw)
        f.attrs["pitch_a"] = 0.5
        f.attrs["pitch_b"] = [0.25, 0.75]
        f.attrs["unit"] = "um"
    return path


def _zarr(path: Path, gamma: np.ndarray, *, chunks, compressors="auto", zip_: bool = False,
          serializer="auto", attrs: dict | None = None) -> Path:
    store = zarr.storage.ZipStore(path, mode="w") if zip_ else path
    attrs = {"pitch_a": 0.5, "pitch_b": [0.25, 0.75], "unit": "um"} if attrs is None else attrs
    g = zarr.open_group(store, mode="w", zarr_format=3, attributes=attrs)
    a = g.create_array("gamma", shape=gamma.shape, chunks=chunks, dtype=gamma.dtype,
                       compressors=compressors, serializer=serializer,
                       config={"write_empty_chunks": True})
    a[...] = gamma
    if zip_:
        store.close()
    return path


def _formats(tmp_path: Path, g: np.ndarray) -> dict[str, Path]:
    c = (2, 2, 3, 6) if g.ndim == 4 else (3, 4)
    return {
        "h5-chunked-gzip": _h5(tmp_path / "c.h5", g, chunks=c, compression="gzip", shuffle=True,
                               fletcher32=True),
        "h5-contiguous": _h5(tmp_path / "k.h5", g),
        "h5-float64": _h5(tmp_path / "d.h5", g.astype(np.float64), chunks=c),
        "zarr-dir-zstd": _zarr(tmp_path / "z.zarr", g, chunks=c),
        "zarr-zip-gzip": _zarr(tmp_path / "z.zarr.zip", g, chunks=c, zip_=True,
                               compressors=zarr.codecs.GzipCodec(level=3)),
        "zarr-dir-bigendian-crc": _zarr(tmp_path / "b.zarr", g, chunks=c, compressors=None,
                                        serializer=zarr.codecs.BytesCodec(endian="big")),
    }


@pytest.mark.parametrize("shape", [(5, 4, 3, 6), (7, 9)])
def test_lazy_reads_equal_the_eager_gamma_and_its_sha256(tmp_path, rng, shape):
    g = _gamma(rng, shape)
    digest = array_sha256(g)
    for name, path in _formats(tmp_path, g).items():
        lazy = load_dataset(path, lazy=True)
        assert isinstance(lazy.gamma, ChunkedGamma), name
        eager = load_dataset(path)
        assert isinstance(eager.gamma, np.ndarray), name
        np.testing.assert_array_equal(eager.gamma, g)
        gl = lazy.gamma
        assert gl.is_lazy and gl.shape == g.shape and gl.ndim == g.ndim
        assert gl.dtype == np.float32 and gl.nbytes == g.nbytes and gl.size == g.size
        assert len(gl.chunks) == g.ndim
        # slabs of one row, an uneven last slab, single rows, negative index, everything
        for a0, a1 in [(0, 1), (1, 3), (2, shape[0]), (shape[0] - 1, shape[0]), (0, shape[0])]:
            s = gl[a0:a1]
            assert s.flags.c_contiguous and s.dtype == np.float32
            np.testing.assert_array_equal(s, g[a0:a1])
        np.testing.assert_array_equal(gl[1], g[1])
        np.testing.assert_array_equal(gl[1:3, 0], g[1:3, 0])  # rows read, then indexed
        np.testing.assert_array_equal(gl[2, 1:], g[2, 1:])
        np.testing.assert_array_equal(gl[-1], g[-1])
        np.testing.assert_array_equal(np.asarray(gl), g)
        assert lazy.sha256 == eager.sha256 == digest, name
        assert (lazy.pitch_a, lazy.pitch_b, lazy.unit) == ((0.5, 0.5), (0.25, 0.75), "um")
        assert (eager.pitch_a, eager.pitch_b, eager.unit) == ((0.5, 0.5), (0.25, 0.75), "um")
        rows = gl.slab_rows(gl.row_bytes * 3)
        assert 1 <= rows <= 3
        back = np.concatenate([s for _, s in gl.iter_slabs(rows)])
        np.testing.assert_array_equal(back, g)
        # pickles as its file name; opened and checked again where unpickled (Dask workers)
        again = pickle.loads(pickle.dumps(gl))
        assert len(pickle.dumps(gl)) < 1000
        np.testing.assert_array_equal(again[0:shape[0]], g)
        gl.close()
        again.close()


def test_a_nan_in_a_slab_is_a_dataset_error_when_that_slab_is_read(tmp_path, rng):
    g = _gamma(rng)
    g[3, 1, 2, 0] = np.nan
    for path in (_h5(tmp_path / "n.h5", g, chunks=(1, 4, 3, 6)),
                 _zarr(tmp_path / "n.zarr", g, chunks=(1, 4, 3, 6))):
        lazy = open_gamma(path)
        np.testing.assert_array_equal(lazy[0:3], g[0:3])  # slabs before it read fine
        with pytest.raises(DatasetError, match="NaN"):
            lazy[2:5]
        with pytest.raises(DatasetError, match="NaN"):
            _ = load_dataset(path, lazy=True).sha256
        with pytest.raises(DatasetError, match="NaN"):
            load_dataset(path)


def test_load_gamma_of_a_zarr_zip_upload(tmp_path, rng):
    g = _gamma(rng)
    p = _zarr(tmp_path / "data.zip", g, chunks=(2, 4, 3, 6), zip_=True)
    info = inspect(p, ".zip", "gamma", {})
    assert info["shape"] == list(g.shape) and info["data_bytes"] == g.nbytes
    assert info["chunks"] == [2, 4, 3, 6] and info["unit"] == "um"
    assert info["pitch_b"] == [0.25, 0.75]
    for lazy in (False, True):
        ds = load_gamma(p, info, lazy=lazy)
        np.testing.assert_array_equal(np.asarray(ds.gamma), g)
    with pytest.raises(DatasetError, match="allowed"):
        inspect(p, ".zip", "gamma", {}, max_data_bytes=g.nbytes - 1)
    # a Zarr directory (batch manifests) is inspected the same way; a file named .zarr is not
    d = _zarr(tmp_path / "dir.zarr", g, chunks=(2, 4, 3, 6))
    assert inspect(d, ".zarr", "gamma", {})["chunks"] == [2, 4, 3, 6]
    (tmp_path / "upload.zarr").write_bytes(p.read_bytes())
    with pytest.raises(DatasetError, match="not a Zarr store"):
        inspect(tmp_path / "upload.zarr", ".zarr", "gamma", {})


# --- hostile HDF5, through the lazy path ---------------------------------------------------------
def _secret(folder: Path) -> Path:
    p = folder / "other-users-secret.bin"
    p.write_bytes(SECRET.tobytes())
    return p


def _hostile_h5(path: Path, build) -> Path:
    with h5py.File(path, "w") as f:
        f.attrs["pitch_a"] = 0.2
        f.attrs["pitch_b"] = 0.2
        build(f)
    return path


def test_hdf5_external_storage_virtual_and_links_are_refused_lazily(tmp_path):
    secret = _secret(tmp_path)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as g:
        g.create_dataset("x", data=SECRET, chunks=(4, 4))

    def vds(f):
        layout = h5py.VirtualLayout((8, 8), np.float32)
        layout[:] = h5py.VirtualSource(str(other), "x", (8, 8))
        f.create_virtual_dataset("gamma", layout)

    cases = {
        # HDF5 forbids external storage with a chunked layout; the contiguous form is the attack
        "external": lambda f: f.create_dataset("gamma", shape=(8, 8), dtype=np.float32,
                                               external=[(str(secret), 0, SECRET.nbytes)]),
        "virtual": vds,
        "link": lambda f: f.__setitem__("gamma", h5py.ExternalLink(str(other), "x")),
    }
    for word, build in cases.items():
        p = _hostile_h5(tmp_path / f"{word}.h5", build)
        for lazy in (True, False):
            with pytest.raises(DatasetError, match=word):
                load_dataset(p, lazy=lazy)
        with pytest.raises(DatasetError, match=word):
            open_gamma(p)


def test_hdf5_chunked_hostile_layouts_are_refused_lazily(tmp_path):
    def sparse(f):
        g = f.create_dataset("gamma", shape=(8, 8), dtype=np.float32, chunks=(4, 4))
        g[:4, :4] = 1  # three chunks never written: would read as the fill value

    def lzf(f):
        f.create_dataset("gamma", data=np.ones((8, 8), np.float32), chunks=(4, 4),
                         compression="lzf")

    def huge(f):  # one 8 x 8192 x 8192 float32 chunk: 2 GiB decoded per read, in a tiny file
        f.create_dataset("gamma", shape=(8, 8192, 8192), dtype=np.float32,
                         chunks=(8, 8192, 8192))

    p = _hostile_h5(tmp_path / "limit.h5", lambda f: f.create_dataset(
        "gamma", data=np.ones((8, 8), np.float32), chunks=(4, 8)))
    with pytest.raises(DatasetError, match="allowed"):  # the service's limit, lazily too
        load_dataset(p, lazy=True, max_bytes=255)
    assert load_dataset(p, lazy=True, max_bytes=256).gamma.shape == (8, 8)
    for word, build in {"chunks": sparse, "filter": lzf}.items():
        p = _hostile_h5(tmp_path / f"{word}.h5", build)
        with pytest.raises(DatasetError, match=word):
            load_dataset(p, lazy=True)
    p = _hostile_h5(tmp_path / "huge.h5", huge)
    assert p.stat().st_size < 1 << 20
    with pytest.raises(DatasetError, match="decodes whole chunks"):
        open_gamma(p)


# --- hostile Zarr --------------------------------------------------------------------------------
def _patch_meta(store: Path, key: str, **changes) -> None:
    p = store / key
    doc = json.loads(p.read_text())
    doc.update(changes)
    p.write_text(json.dumps(doc))


def test_zarr_symbolic_links_out_of_the_store_are_refused(tmp_path, rng):
    secret = _secret(tmp_path)
    g = _gamma(rng, (8, 8))
    p = _zarr(tmp_path / "a.zarr", g, chunks=(8, 8), compressors=None)
    chunk = p / "gamma" / "c" / "0" / "0"
    chunk.unlink()
    os.symlink(secret, chunk)  # a chunk that is the other user's file, byte for byte
    with pytest.raises(DatasetError, match="symbolic link"):
        load_dataset(p, lazy=True)
    # a whole array directory that is a link to another store
    q = _zarr(tmp_path / "b.zarr", g, chunks=(8, 8), compressors=None)
    other = _zarr(tmp_path / "other.zarr", SECRET, chunks=(8, 8), compressors=None)
    import shutil

    shutil.rmtree(q / "gamma")
    os.symlink(other / "gamma", q / "gamma")
    with pytest.raises(DatasetError, match="symbolic link"):
        load_dataset(q)
    # the store itself given as a link is refused too
    link = tmp_path / "link.zarr"
    os.symlink(other, link)
    with pytest.raises(DatasetError, match="link"):
        load_dataset(link)


def test_zarr_keys_cannot_leave_the_store(tmp_path, rng):
    g = _gamma(rng, (8, 8))
    p = _zarr(tmp_path / "sep.zarr", g, chunks=(8, 8), compressors=None)
    _patch_meta(p, "gamma/zarr.json", chunk_key_encoding={
        "name": "default", "configuration": {"separator": "/../../"}})
    with pytest.raises(DatasetError, match="separator"):
        load_dataset(p)
    from cpi_cl.files.zarr_reader import DirectoryStore

    store = DirectoryStore(p)
    for key in ("../secret", "gamma/../../x", "/etc/passwd", "gamma//c"):
        with pytest.raises(DatasetError, match="leaves"):
            store.get(key, 100)
    os.mkfifo(p / "gamma" / "fifo")  # a special file is refused, never opened for reading
    with pytest.raises(DatasetError, match="regular file"):
        store.get("gamma/fifo", 100)
    # a zip member named like a path outside is only a name: nothing is extracted or opened
    z = tmp_path / "trav.zip"
    _zarr(z, g, chunks=(8, 8), zip_=True, compressors=None)
    with zipfile.ZipFile(z, "a") as zf:
        zf.writestr("../../escape", b"x")
    np.testing.assert_array_equal(load_dataset(z).gamma, g)
    assert not (tmp_path.parent / "escape").exists()


def test_zarr_unsafe_metadata_is_refused(tmp_path, rng):
    g = _gamma(rng, (8, 8))
    bad_meta = {
        "codec": {"codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                             {"name": "blosc", "configuration": {}}]},
        "sharding": {"codecs": [{"name": "sharding_indexed", "configuration": {}}]},
        "transformers": {"storage_transformers": [{"name": "x"}]},
        "data_type": {"data_type": "complex64"},
        "grid": {"chunk_grid": {"name": "rectilinear", "configuration": {}}},
        "chunk shape": {"chunk_grid": {"name": "regular",
                                       "configuration": {"chunk_shape": [1 << 20, 1 << 20]}}},
        "format": {"zarr_format": 2},
        "negative": {"shape": [-8, 8]},
    }
    words = {"codec": "codec", "sharding": "codec", "transformers": "transformers",
             "data_type": "real numbers", "grid": "regular", "chunk shape": "chunks",
             "format": "v3", "negative": "negative"}
    for name, change in bad_meta.items():
        p = _zarr(tmp_path / f"{name.replace(' ', '_')}.zarr", g, chunks=(8, 8),
                  compressors=None)
        _patch_meta(p, "gamma/zarr.json", **change)
        with pytest.raises(DatasetError, match=words[name]):
            load_dataset(p, lazy=True)


def test_zarr_huge_declared_shape_or_chunk_is_refused_without_allocating(tmp_path, rng):
    g = _gamma(rng, (8, 8))
    p = _zarr(tmp_path / "big.zarr", g, chunks=(8, 8), compressors=None)
    # a 4 TB Gamma declared in a few bytes of JSON, chunks of 1 GiB
    _patch_meta(p, "gamma/zarr.json", shape=[1 << 20, 1 << 20],
                chunk_grid={"name": "regular",
                            "configuration": {"chunk_shape": [1 << 14, 1 << 14]}})
    with pytest.raises(DatasetError, match="chunks"):
        load_dataset(p, lazy=True)
    # small chunks, but more of them than allowed
    _patch_meta(p, "gamma/zarr.json",
                chunk_grid={"name": "regular", "configuration": {"chunk_shape": [8, 8]}})
    with pytest.raises(DatasetError, match="chunks"):
        load_dataset(p, lazy=True)
    # the declared size against the caller's limit (the service's quota)
    q = _zarr(tmp_path / "q.zarr", g, chunks=(4, 8), compressors=None)
    with pytest.raises(DatasetError, match="allowed"):
        load_dataset(q, lazy=True, max_bytes=g.nbytes - 1)
    assert load_dataset(q, lazy=True, max_bytes=g.nbytes).gamma.shape == (8, 8)


def test_zarr_missing_oversized_or_inflating_chunks_are_refused(tmp_path, rng):
    g = _gamma(rng, (8, 8))
    p = _zarr(tmp_path / "m.zarr", g, chunks=(4, 8), compressors=None)
    (p / "gamma" / "c" / "1" / "0").unlink()
    with pytest.raises(DatasetError, match="missing"):
        load_dataset(p, lazy=True)
    q = _zarr(tmp_path / "o.zarr", g, chunks=(4, 8), compressors=None)
    (q / "gamma" / "c" / "0" / "0").write_bytes(bytes(1 << 20))
    with pytest.raises(DatasetError, match="stores"):
        load_dataset(q, lazy=True)
    # an uncompressed chunk shorter than its chunk: refused when the store is opened (an upload
    # is inspected this way), not only when a job reads that chunk
    short = _zarr(tmp_path / "s.zarr", g, chunks=(4, 8), compressors=None)
    (short / "gamma" / "c" / "0" / "0").write_bytes(bytes(11))
    with pytest.raises(DatasetError, match="stores 11 bytes for 128"):
        load_dataset(short, lazy=True)
    from cpi_cl.files.dataset_files import inspect

    with pytest.raises(DatasetError, match="stores 11 bytes"):
        inspect(short, ".zarr", "gamma", {})
    # a gzip chunk that inflates to 64 MiB in a 128-byte chunk's slot
    r = _zarr(tmp_path / "bomb.zarr", g, chunks=(4, 8), compressors=zarr.codecs.GzipCodec())
    bomb = zlib.compress(bytes(64 << 20), 9)[:4096]
    (r / "gamma" / "c" / "0" / "0").write_bytes(bomb)
    with pytest.raises(DatasetError):
        load_dataset(r, lazy=True).gamma[0:4]
    # a zstd chunk that declares more than one chunk of content
    from numcodecs.zstd import Zstd

    s = _zarr(tmp_path / "zbomb.zarr", g, chunks=(4, 8))
    (s / "gamma" / "c" / "0" / "0").write_bytes(bytes(Zstd(level=1).encode(bytes(1 << 16))))
    with pytest.raises(DatasetError, match="zstd"):
        load_dataset(s, lazy=True).gamma[0:4]
    # a chunk with a crc32c that does not match
    t = tmp_path / "crc.zarr"
    gz = zarr.open_group(t, mode="w", zarr_format=3, attributes={"pitch_a": 1, "pitch_b": 1})
    a = gz.create_array("gamma", shape=(8, 8), chunks=(4, 8), dtype="float32",
                        compressors=[zarr.codecs.Crc32cCodec()],
                        config={"write_empty_chunks": True})
    a[...] = g
    np.testing.assert_array_equal(load_dataset(t).gamma, g)
    c = t / "gamma" / "c" / "0" / "0"
    raw = bytearray(c.read_bytes())
    raw[0] ^= 1
    c.write_bytes(bytes(raw))
    with pytest.raises(DatasetError, match="crc32c"):
        load_dataset(t)


def test_zarr_zip_tricks_are_refused(tmp_path, rng):
    g = _gamma(rng, (8, 8))
    p = _zarr(tmp_path / "dup.zip", g, chunks=(8, 8), zip_=True, compressors=None)
    with zipfile.ZipFile(p, "a") as zf, pytest.warns(UserWarning):
        zf.writestr("gamma/zarr.json", b"{}")  # a second member of the same name
    with pytest.raises(DatasetError, match="two zip members"):
        load_dataset(p)
    with pytest.raises(DatasetError, match="two zip members"):
        inspect(p, ".zip", "gamma", {})
    q = tmp_path / "bz.zip"
    with zipfile.ZipFile(q, "w", compression=zipfile.ZIP_BZIP2) as zf:
        zf.writestr("zarr.json", json.dumps({"zarr_format": 3, "node_type": "group"}))
    with pytest.raises(DatasetError, match="compression"):
        load_dataset(q)
    r = tmp_path / "notzip.zip"
    r.write_bytes(b"PK\x03\x04 not really")
    with pytest.raises(DatasetError):
        inspect(r, ".zip", "gamma", {})


def test_info_reports_chunking_and_refocus_memory(tmp_path, rng):
    from cpi_cl.volumes.info import describe, summary_lines

    g = _gamma(rng, (6, 4, 3, 6))
    for path, storage in ((_h5(tmp_path / "i.h5", g, chunks=(2, 4, 3, 6), compression="gzip"),
                           "hdf5-chunked"),
                          (_zarr(tmp_path / "i.zarr", g, chunks=(3, 4, 3, 6)), "zarr"),
                          (_zarr(tmp_path / "i.zarr.zip", g, chunks=(1, 4, 3, 6), zip_=True),
                           "zarr")):
        d = describe(path)
        assert d["kind"] == "dataset" and d["gamma_sha256"] == array_sha256(g)
        assert d["chunking"]["storage"] == storage
        assert tuple(d["chunking"]["chunks"]) == open_gamma(path).chunks
        mem = d["refocus_memory"]
        assert mem["gamma_bytes"] == g.nbytes and mem["in_core"] > g.nbytes
        assert 0 < mem["streamed_min"] <= mem["in_core"]
        assert (d["value_min"], d["value_max"]) == (float(g.min()), float(g.max()))
        text = "\n".join(summary_lines(d))
        assert f"storage {storage}" in text and "refocus peak memory" in text


def test_refocus_reads_chunked_hdf5_and_zarr_like_npz(tmp_path):
    """`cpi-cl refocus` on the same dataset as .npz, chunked .h5, Zarr directory and zip
    (converted by `cpi-cl rechunk`) gives the same planes."""
    from cpi_cl.cli.main import main

    sim = tmp_path / "s.npz"
    assert main(["simulate", "-o", str(sim), "--optics", "arbitrary-planes", "--f", "100",
                 "--za", "210", "--zb", "190", "--layer", "195:slits", "--shape-a", "16,16",
                 "--shape-b", "16,16", "--pitch-a", "0.2", "--pitch-b", "0.2"]) == 0
    stacks = {}
    for name, extra in (("s.npz", None), ("c.h5", ["--chunks", "1,16,16,16"]),
                        ("c.zarr", ["--compression", "zstd"]), ("c.zarr.zip", [])):
        src = tmp_path / name
        if extra is not None:
            assert main(["rechunk", str(sim), str(src), *extra]) == 0
        out = tmp_path / f"r-{name}.npz"
        assert main(["refocus", str(src), "-o", str(out), "--optics", "arbitrary-planes",
                     "--f", "100", "--za", "210", "--zb", "190", "--z", "192,195"]) == 0
        with np.load(out) as z:
            stacks[name] = {k: z[k] for k in z.files if k.startswith("image_")}
    ref = stacks.pop("s.npz")
    assert ref
    for name, st in stacks.items():
        for k, v in ref.items():
            np.testing.assert_array_equal(st[k], v, err_msg=name)
