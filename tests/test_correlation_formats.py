"""Frame readers: every input format written to disk and read back, and every bad input."""

from __future__ import annotations

import zipfile

import h5py
import numpy as np
import pytest
import tifffile

from cpi_cl.correlation import (
    Binning,
    RawSpec,
    Roi,
    correlate_arrays,
    correlate_sources,
    open_frames,
    resolve_layout,
)
from cpi_cl.errors import CPIError, FramesError


def frames(rng, n=120, shape=(6, 10), dtype=np.uint16):
    if np.dtype(dtype).kind == "f":
        return (rng.standard_normal((n, *shape)) * 10 + 500).astype(dtype)
    hi = 2 if dtype == np.bool_ else np.iinfo(dtype).max
    return rng.integers(0, hi, size=(n, *shape)).astype(dtype)


def correlate_files(spec_a, spec_b, *, raw=None, packed_width=None, roi_a=None, roi_b=None,
                    **kw):
    sa = open_frames(spec_a, raw=raw, packed_width=packed_width)
    sb = None if spec_b is None else open_frames(spec_b, raw=raw, packed_width=packed_width)
    try:
        la = resolve_layout("a", sa, roi_a, kw.pop("bin_a", Binning()))
        lb = resolve_layout("b", sb or sa, roi_b, kw.pop("bin_b", Binning()))
        return correlate_sources(sa, sb, la, lb, path="numpy", chunk_frames=32, **kw)
    finally:
        sa.close()
        if sb is not None:
            sb.close()


def same_as_arrays(res, a, b, **kw):
    ref = correlate_arrays(a, b, path="numpy", chunk_frames=32, **kw)
    np.testing.assert_array_equal(res.gamma, ref.gamma)
    np.testing.assert_array_equal(res.frame_sums_a, ref.frame_sums_a)


# ------------------------------------------------------------------------------------------------
# formats
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.bool_])
def test_npy_memory_mapped(rng, tmp_path, dtype):
    a, b = frames(rng, dtype=dtype), frames(rng, shape=(3, 4), dtype=dtype)
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    src = open_frames(tmp_path / "a.npy")
    assert type(src).__name__ == "MmapSource" and src.n_frames == 120
    src.close()
    res = correlate_files(tmp_path / "a.npy", tmp_path / "b.npy")
    same_as_arrays(res, a, b)
    assert len(res.inputs) == 2 and len(res.inputs[0]["sha256"]) == 64


def test_npy_big_endian_and_1d(rng, tmp_path):
    a = frames(rng, shape=(11,)).astype(">u2")
    b = frames(rng, shape=(7,), dtype=np.float32).astype(">f4")
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", b)
    res = correlate_files(tmp_path / "a.npy", tmp_path / "b.npy")
    assert res.gamma.shape == (11, 7)
    same_as_arrays(res, a.astype(np.uint16), b.astype(np.float32))


@pytest.mark.parametrize("compressed", [False, True])
def test_npz_members(rng, tmp_path, compressed):
    a, b = frames(rng), frames(rng, shape=(4, 4))
    save = np.savez_compressed if compressed else np.savez
    save(tmp_path / "s.npz", frames=a, other=b)
    res = correlate_files(f"{tmp_path / 's.npz'}", f"{tmp_path / 's.npz'}::other")
    same_as_arrays(res, a, b)
    src = open_frames(tmp_path / "s.npz")
    assert type(src).__name__ == ("NpzStreamSource" if compressed else "MmapSource")
    src.close()
    save(tmp_path / "two.npz", x=a, y=b)
    with pytest.raises(FramesError, match="name the frame array"):
        open_frames(tmp_path / "two.npz")
    with pytest.raises(FramesError, match="no array 'z'"):
        open_frames(f"{tmp_path / 'two.npz'}::z")


@pytest.mark.parametrize("chunks", [None, (7, 6, 10)])
def test_hdf5_dataset(rng, tmp_path, chunks):
    a, b = frames(rng), frames(rng, shape=(5, 3), dtype=np.float32)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f.create_dataset("entry/frames", data=a, chunks=chunks)
        f.create_dataset("entry/other", data=b)
    res = correlate_files(f"{tmp_path / 'f.h5'}::/entry/frames",
                          f"{tmp_path / 'f.h5'}::/entry/other")
    same_as_arrays(res, a, b)
    # automatic choice: the dataset named "frames"
    src = open_frames(tmp_path / "f.h5")
    assert src.name.endswith("/entry/frames")
    src.close()


def test_hdf5_compressed(rng, tmp_path):
    a = frames(rng)
    with h5py.File(tmp_path / "c.h5", "w") as f:
        f.create_dataset("frames", data=a, chunks=(10, 6, 10), compression="gzip")
    res = correlate_files(tmp_path / "c.h5", None, roi_a=Roi(0, 0, 5, 6), roi_b=Roi(5, 0, 5, 6))
    same_as_arrays(res, a[:, :, :5], a[:, :, 5:])


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.bool_])
def test_multipage_tiff(rng, tmp_path, dtype):
    a, b = frames(rng, n=40, dtype=dtype), frames(rng, n=40, shape=(4, 5), dtype=dtype)
    tifffile.imwrite(tmp_path / "a.tif", a)
    with tifffile.TiffWriter(tmp_path / "b.tiff") as tw:  # one page per write, no shaped series
        for frame in b:
            tw.write(frame, contiguous=False)
    res = correlate_files(tmp_path / "a.tif", tmp_path / "b.tiff")
    same_as_arrays(res, a.astype(np.uint8) if dtype == np.bool_ else a,
                   b.astype(np.uint8) if dtype == np.bool_ else b)


@pytest.mark.parametrize("name,dtype", [("uint8", "u1"), ("uint16", "<u2"), ("uint16be", ">u2"),
                                        ("float32", "<f4"), ("float32be", ">f4")])
def test_raw_binary(rng, tmp_path, name, dtype):
    a = frames(rng, dtype=np.dtype(dtype).newbyteorder("="))
    (tmp_path / "a.raw").write_bytes(b"HEADER" + a.astype(dtype).tobytes())
    b = frames(rng, shape=(2, 3), dtype=np.uint16)
    np.save(tmp_path / "b.npy", b)
    sa = open_frames(tmp_path / "a.raw", raw=RawSpec(name, (120, 6, 10), offset=6))
    sb = open_frames(tmp_path / "b.npy")
    la, lb = resolve_layout("a", sa, None, Binning()), resolve_layout("b", sb, None, Binning())
    res = correlate_sources(sa, sb, la, lb, path="numpy", chunk_frames=32)
    same_as_arrays(res, a, b)
    auto = open_frames(tmp_path / "a.raw", raw=RawSpec(name, (-1, 6, 10), offset=6))
    assert auto.n_frames == 120


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_bit_packed_frames(rng, tmp_path, path):
    """1-bit frames (SPAD arrays): packed rows, ROI starting mid-byte, raw and .npy."""
    bits = rng.random((300, 5, 21)) < 0.3
    packed = np.packbits(bits, axis=-1)  # [frame, y, 3 bytes]
    packed.tofile(tmp_path / "spad.bin")
    np.save(tmp_path / "spad.npy", packed)
    roi_a, roi_b = Roi(3, 0, 9, 5), Roi(13, 1, 8, 4)
    ref = correlate_arrays(bits.astype(np.uint8), roi_a=roi_a, roi_b=roi_b, path="numpy",
                           chunk_frames=32)
    for spec, kw in ((tmp_path / "spad.bin", {"raw": RawSpec("bit1", (300, 5, 21))}),
                     (tmp_path / "spad.npy", {"packed_width": 21})):
        sa = open_frames(spec, **kw)
        la = resolve_layout("a", sa, roi_a, Binning())
        lb = resolve_layout("b", sa, roi_b, Binning())
        res = correlate_sources(sa, None, la, lb, path=path, chunk_frames=64)
        sa.close()
        assert res.layout_a["bit_packed"]
        np.testing.assert_allclose(res.gamma, ref.gamma, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(res.frame_sums_b, ref.frame_sums_b)


# ------------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------------
def test_truncated_npy(rng, tmp_path):
    np.save(tmp_path / "a.npy", frames(rng))
    data = (tmp_path / "a.npy").read_bytes()
    (tmp_path / "t.npy").write_bytes(data[: len(data) - 100])
    with pytest.raises(FramesError, match="truncated"):
        open_frames(tmp_path / "t.npy")


def test_lying_npy_header(rng, tmp_path):
    """A header that claims 1000 frames over a file holding 120."""
    a = frames(rng)
    np.save(tmp_path / "a.npy", a)
    data = bytearray((tmp_path / "a.npy").read_bytes())
    text = data[:128].decode("latin1")
    assert "(120, 6, 10)" in text
    data[:128] = text.replace("(120, 6, 10)", "(999, 6, 10)").encode("latin1")
    (tmp_path / "lie.npy").write_bytes(bytes(data))
    with pytest.raises(FramesError, match="truncated.*999"):
        open_frames(tmp_path / "lie.npy")


def test_npy_pickle_and_garbage_refused(tmp_path):
    np.save(tmp_path / "o.npy", np.array([{"a": 1}] * 3, dtype=object), allow_pickle=True)
    with pytest.raises(FramesError, match="object arrays"):
        open_frames(tmp_path / "o.npy")
    (tmp_path / "g.npy").write_bytes(b"not an npy file at all")
    with pytest.raises(FramesError, match="not a valid .npy"):
        open_frames(tmp_path / "g.npy")


@pytest.mark.parametrize("dtype", [np.int32, np.float64, np.int16, np.complex64, np.uint32])
def test_unsupported_dtypes(rng, tmp_path, dtype):
    np.save(tmp_path / "x.npy", np.zeros((4, 3, 3), dtype=dtype))
    with pytest.raises(FramesError, match="unsupported dtype"):
        open_frames(tmp_path / "x.npy")
    with h5py.File(tmp_path / "x.h5", "w") as f:
        f["frames"] = np.zeros((4, 3, 3), dtype=dtype)
    with pytest.raises(FramesError, match="unsupported dtype"):
        open_frames(tmp_path / "x.h5")


def test_fortran_npy_refused(tmp_path):
    np.save(tmp_path / "f.npy", np.asfortranarray(np.zeros((4, 3, 5), np.uint16)))
    with pytest.raises(FramesError, match="Fortran"):
        open_frames(tmp_path / "f.npy")


def test_truncated_and_lying_npz(rng, tmp_path):
    a = frames(rng)
    np.savez(tmp_path / "s.npz", frames=a)
    data = (tmp_path / "s.npz").read_bytes()
    (tmp_path / "cut.npz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FramesError):
        open_frames(tmp_path / "cut.npz")
    # a stored member whose npy header claims more frames than the member holds
    buf = bytearray(data)
    pos = buf.find(b"(120, 6, 10)")
    buf[pos : pos + 12] = b"(999, 6, 10)"
    (tmp_path / "lie.npz").write_bytes(bytes(buf))
    with pytest.raises(FramesError, match="truncated"):
        open_frames(tmp_path / "lie.npz")
    # a deflated member cut short: detected while reading
    np.savez_compressed(tmp_path / "c.npz", frames=a)
    with zipfile.ZipFile(tmp_path / "c.npz") as z:
        raw = z.read("frames.npy")
    with zipfile.ZipFile(tmp_path / "short.npz", "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("frames.npy", raw[:-200])
    with pytest.raises(FramesError, match="truncated"):
        open_frames(tmp_path / "short.npz")


def test_truncated_hdf5(rng, tmp_path):
    with h5py.File(tmp_path / "f.h5", "w") as f:
        f["frames"] = frames(rng)
    data = (tmp_path / "f.h5").read_bytes()
    (tmp_path / "t.h5").write_bytes(data[: len(data) - 4000])
    with pytest.raises(FramesError):
        open_frames(tmp_path / "t.h5")


def test_hdf5_unwritten_chunks(rng, tmp_path):
    """A chunked dataset whose later chunks were never written (an aborted acquisition)."""
    with h5py.File(tmp_path / "p.h5", "w") as f:
        ds = f.create_dataset("frames", shape=(100, 6, 10), dtype=np.uint16, chunks=(10, 6, 10))
        ds[:30] = frames(rng, n=30)
    with pytest.raises(FramesError, match="3 of 10 chunks"):
        open_frames(tmp_path / "p.h5")
    with h5py.File(tmp_path / "e.h5", "w") as f:
        f.create_dataset("frames", shape=(100, 6, 10), dtype=np.uint16)
    with pytest.raises(FramesError, match="never written"):
        open_frames(tmp_path / "e.h5")


def test_truncated_tiff(rng, tmp_path):
    tifffile.imwrite(tmp_path / "a.tif", frames(rng, n=50))
    data = (tmp_path / "a.tif").read_bytes()
    (tmp_path / "t.tif").write_bytes(data[: len(data) // 2])
    with pytest.raises(FramesError):
        src = open_frames(tmp_path / "t.tif")
        src.read(0, src.n_frames)
    with tifffile.TiffWriter(tmp_path / "p.tif") as tw:
        for f in frames(rng, n=20):
            tw.write(f, contiguous=False)
    data = (tmp_path / "p.tif").read_bytes()
    (tmp_path / "pt.tif").write_bytes(data[: len(data) - 300])
    with pytest.raises(FramesError):
        src = open_frames(tmp_path / "pt.tif")
        src.read(0, src.n_frames)


def test_raw_size_mismatch(rng, tmp_path):
    frames(rng).tofile(tmp_path / "a.raw")
    with pytest.raises(FramesError, match="truncated"):
        open_frames(tmp_path / "a.raw", raw=RawSpec("uint16", (121, 6, 10)))
    with pytest.raises(FramesError, match="declared shape"):
        open_frames(tmp_path / "a.raw", raw=RawSpec("uint16", (119, 6, 10)))
    with pytest.raises(FramesError, match="whole number"):
        open_frames(tmp_path / "a.raw", raw=RawSpec("uint16", (-1, 7, 10)))
    with pytest.raises(FramesError, match="raw dtype"):
        RawSpec("int64", (1, 2, 3))
    with pytest.raises(FramesError, match="--raw-dtype"):
        open_frames(tmp_path / "a.raw")


def test_empty_stacks(tmp_path):
    np.save(tmp_path / "e.npy", np.zeros((0, 4, 4), np.uint16))
    with pytest.raises(FramesError, match="empty"):
        open_frames(tmp_path / "e.npy")
    np.save(tmp_path / "z.npy", np.zeros((5, 0, 4), np.uint16))
    with pytest.raises(FramesError, match="empty axis"):
        open_frames(tmp_path / "z.npy")
    (tmp_path / "e.raw").write_bytes(b"")
    with pytest.raises(FramesError):
        open_frames(tmp_path / "e.raw", raw=RawSpec("uint16", (-1, 4, 4)))
    with pytest.raises(FramesError, match="frame stack"):
        np.save(tmp_path / "v.npy", np.zeros(10, np.uint16))
        open_frames(tmp_path / "v.npy")
    with pytest.raises(FramesError, match="not found"):
        open_frames(tmp_path / "missing.npy")
    with pytest.raises(FramesError, match="unknown frame file type"):
        (tmp_path / "x.jpg").write_bytes(b"xx")
        open_frames(tmp_path / "x.jpg")


def test_different_frame_counts(rng, tmp_path):
    np.save(tmp_path / "a.npy", frames(rng, n=100))
    np.save(tmp_path / "b.npy", frames(rng, n=99))
    with pytest.raises(FramesError, match="same number of frames"):
        correlate_files(tmp_path / "a.npy", tmp_path / "b.npy")


def test_roi_outside_sensor_and_bad_bins(rng):
    a = frames(rng)  # 6 x 10 sensor
    with pytest.raises(FramesError, match="outside"):
        correlate_arrays(a, roi_a=Roi(8, 0, 4, 2), roi_b=Roi(0, 0, 2, 2))
    with pytest.raises(FramesError, match="outside"):
        correlate_arrays(a, roi_a=Roi(0, 0, 2, 2), roi_b=Roi(0, -1, 2, 2))
    with pytest.raises(FramesError, match="empty"):
        correlate_arrays(a, roi_a=Roi(0, 0, 0, 2), roi_b=Roi(0, 0, 2, 2))
    with pytest.raises(FramesError, match="not divisible"):
        correlate_arrays(a, frames(rng, shape=(4, 4)), bin_a=Binning(4, 4))
    cropped = correlate_arrays(a, frames(rng, shape=(4, 4)), bin_a=Binning(4, 4, crop=True),
                               path="numpy")
    assert cropped.layout_a["roi"] == [0, 0, 8, 4] and cropped.gamma.shape[:2] == (1, 2)
    assert cropped.layout_a["requested_roi"] == [0, 0, 10, 6]
    with pytest.raises(FramesError, match="1D"):
        correlate_arrays(frames(rng, shape=(8,)), frames(rng, shape=(3, 3)))
    with pytest.raises(CPIError, match="kappa"):
        correlate_arrays(a, a, kappa=2)


@pytest.mark.parametrize("path", ["numpy", "opencl"])
def test_nan_frames(rng, tmp_path, path):
    a = frames(rng, dtype=np.float32)
    a[77, 2, 3] = np.nan
    np.save(tmp_path / "a.npy", a)
    np.save(tmp_path / "b.npy", frames(rng, dtype=np.float32))
    with pytest.raises(FramesError, match="frame 77 contains NaN"):
        sa, sb = open_frames(tmp_path / "a.npy"), open_frames(tmp_path / "b.npy")
        la, lb = resolve_layout("a", sa, None, Binning()), resolve_layout("b", sb, None, Binning())
        correlate_sources(sa, sb, la, lb, path=path, chunk_frames=32)
    b = frames(rng, dtype=np.float32)
    b[3, 0, 0] = np.inf
    with pytest.raises(FramesError, match="D_B: frame 3"):
        correlate_arrays(frames(rng, dtype=np.float32), b, path=path)


def test_hdf5_compact_dataset(rng, tmp_path):
    a, b = frames(rng, n=20, shape=(4, 5)), frames(rng, n=20, shape=(3, 3))
    with h5py.File(tmp_path / "k.h5", "w") as f:
        dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        dcpl.set_layout(h5py.h5d.COMPACT)
        space = h5py.h5s.create_simple(a.shape)
        dsid = h5py.h5d.create(f.id, b"frames", h5py.h5t.STD_U16LE, space, dcpl=dcpl)
        dsid.write(h5py.h5s.ALL, h5py.h5s.ALL, a)
        f["b"] = b
    res = correlate_files(tmp_path / "k.h5", f"{tmp_path / 'k.h5'}::b")
    same_as_arrays(res, a, b)


def test_tiff_modes(rng, tmp_path):
    """Contiguous stacks are memory-mapped (either byte order); compressed ones read by pages."""
    a, b = frames(rng, n=30), frames(rng, n=30, shape=(3, 7), dtype=np.float32)
    tifffile.imwrite(tmp_path / "be.tif", a, byteorder=">")
    tifffile.imwrite(tmp_path / "z.tif", b, compression="zlib")
    sa, sb = open_frames(tmp_path / "be.tif"), open_frames(tmp_path / "z.tif")
    assert sa._mode == "contiguous" and sb._mode in ("series", "pages")
    la, lb = resolve_layout("a", sa, None, Binning()), resolve_layout("b", sb, None, Binning())
    res = correlate_sources(sa, sb, la, lb, path="numpy", chunk_frames=32)
    sa.close()
    sb.close()
    same_as_arrays(res, a, b)
