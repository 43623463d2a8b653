"""The CLI's one pass over a mapped Gamma: ``load_dataset(mmap=True, lazy=True)`` of a
contiguous float32 HDF5 makes no pass of its own (:class:`cpi_cl.files.chunked.MappedGamma`); the
engine's upload checks it finite and hashes it in a thread beside the copy into the device
layout; the digest is remembered per unchanged file and recomputed when the file changes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from cpi_cl.engines import opencl
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import DatasetError
from cpi_cl.files import chunked
from cpi_cl.files.chunked import ChunkedGamma, MappedGamma
from cpi_cl.files.dataset import Dataset, load_dataset
from cpi_cl.model import sampling
from cpi_cl.model.optics import CorrelationLightFieldMicroscope, plan_from_model
from cpi_cl.refocus import refocus_stack
from cpi_cl.system.hashing import array_sha256


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("CPI_CL_CACHE_DIR", str(folder))
    monkeypatch.delenv("CPI_CL_DISK_CACHE", raising=False)
    # a test's file was written (its ctime set) just now: remember it at once
    monkeypatch.setattr(chunked, "DIGEST_SETTLE_S", 0.0)
    with sampling._CACHE_LOCK:
        sampling._CACHE.clear()
    return folder


def write_h5(path: Path, gamma: np.ndarray) -> Path:
    import h5py

    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=gamma)
        f.attrs["pitch_a"] = 0.013
        f.attrs["pitch_b"] = 0.026
        f.attrs["unit"] = "mm"
    return path


def clm_plan(aperture: bool):
    model = CorrelationLightFieldMicroscope(30.0, 4.2, 0.32)
    return plan_from_model(model, np.linspace(28.0, 30.0, 5), transform="aperture",
                           aperture_radius=0.05 if aperture else None)


def digests(folder: Path) -> list[Path]:
    d = folder / "gamma-sha256"
    return sorted(d.glob("*.bin")) if d.is_dir() else []


@pytest.mark.parametrize("hash_in_thread", [True, False])
@pytest.mark.parametrize("aperture", [False, True])
def test_the_mapped_one_pass_gives_the_images_and_digest_of_a_read(rng, tmp_path, cache,
                                                                   monkeypatch, aperture,
                                                                   hash_in_thread):
    """Pieces of one row (so the hash thread runs several pieces behind the copy, or each is
    hashed after its copy): the same images, bit for bit, as Gamma read into memory, and the
    sha256 of its bytes."""
    monkeypatch.setattr(opencl, "UPLOAD_PIECE_BYTES", 1)
    monkeypatch.setattr(opencl, "HASH_IN_THREAD", hash_in_thread)
    gamma = rng.random((13, 11, 9, 10), dtype=np.float32)
    path = write_h5(tmp_path / "g.h5", gamma)
    mapped = load_dataset(path, mmap=True, lazy=True)
    assert isinstance(mapped.gamma, MappedGamma) and "sha256" not in mapped.__dict__
    view = mapped.gamma[2:4]
    assert not view.flags.writeable and view.flags.c_contiguous
    np.testing.assert_array_equal(view, gamma[2:4])
    plan = clm_plan(aperture)
    ref = refocus_stack(Dataset.create(gamma, 0.013, 0.026, unit="mm"), plan, OpenCLEngine())
    got = refocus_stack(mapped, plan, OpenCLEngine())
    assert got.meta["dataset_sha256"] == ref.meta["dataset_sha256"] == array_sha256(gamma)
    for a, b in zip(ref.planes, got.planes, strict=True):
        np.testing.assert_array_equal(a.image, b.image)


def test_the_digest_is_remembered_per_unchanged_file(rng, tmp_path, cache):
    gamma = rng.random((6, 5, 7, 8), dtype=np.float32)
    path = write_h5(tmp_path / "g.h5", gamma)
    plan = clm_plan(False)
    first = refocus_stack(load_dataset(path, mmap=True, lazy=True), plan, OpenCLEngine())
    assert len(digests(cache)) == 1
    again = load_dataset(path, mmap=True, lazy=True)
    assert again.gamma.known_sha256() == array_sha256(gamma) == first.meta["dataset_sha256"]
    assert refocus_stack(again, plan, OpenCLEngine()).meta["dataset_sha256"] == \
        array_sha256(gamma)
    # the file rewritten in place (same inode and size, other values): its mtime and ctime
    # change, so the digest is taken again
    other = rng.random(gamma.shape, dtype=np.float32)
    again.gamma.close()
    ino = path.stat().st_ino
    write_h5(path, other)
    assert path.stat().st_ino == ino
    changed = load_dataset(path, mmap=True, lazy=True)
    assert changed.gamma.known_sha256() is None
    assert changed.sha256 == array_sha256(other) != array_sha256(gamma)
    assert load_dataset(path, mmap=True, lazy=True).gamma.known_sha256() == array_sha256(other)


def test_a_file_changed_just_before_it_was_opened_is_not_remembered(rng, tmp_path, cache,
                                                                     monkeypatch):
    """Within its timestamps' granularity a file may still change unseen ("racy"): no entry
    for a file changed less than DIGEST_SETTLE_S before it was opened."""
    monkeypatch.setattr(chunked, "DIGEST_SETTLE_S", 3600.0)
    gamma = rng.random((6, 5, 7, 8), dtype=np.float32)
    ds = load_dataset(write_h5(tmp_path / "g.h5", gamma), mmap=True, lazy=True)
    assert ds.sha256 == array_sha256(gamma)
    assert digests(cache) == []
    assert load_dataset(tmp_path / "g.h5", mmap=True, lazy=True).gamma.known_sha256() is None


def test_a_crafted_digest_entry_of_the_wrong_shape_is_ignored(rng, tmp_path, cache):
    from cpi_cl.system import diskcache

    gamma = rng.random((6, 5, 7, 8), dtype=np.float32)
    g = load_dataset(write_h5(tmp_path / "g.h5", gamma), mmap=True, lazy=True).gamma
    diskcache.store(chunked.DIGEST_NAMESPACE, g._digest_key(),
                    {"sha256": np.zeros(31, np.uint8)})
    assert g.known_sha256() is None
    assert g.sha256() == array_sha256(gamma)


def test_a_mapped_gamma_with_nan_is_refused_by_the_refocus(rng, tmp_path, cache):
    gamma = rng.random((6, 5, 7, 8), dtype=np.float32)
    gamma[4, 1, 2, 3] = np.inf
    ds = load_dataset(write_h5(tmp_path / "g.h5", gamma), mmap=True, lazy=True)
    with pytest.raises(DatasetError, match="NaN or Inf"):
        refocus_stack(ds, clm_plan(False), OpenCLEngine())
    assert digests(cache) == []


def test_streaming_a_mapped_gamma_matches_in_core(rng, tmp_path, cache):
    gamma = rng.random((13, 11, 9, 10), dtype=np.float32)
    path = write_h5(tmp_path / "g.h5", gamma)
    plan = clm_plan(True)
    ref = refocus_stack(Dataset.create(gamma, 0.013, 0.026, unit="mm"), plan, OpenCLEngine())
    got = refocus_stack(load_dataset(path, mmap=True, lazy=True), plan,
                        OpenCLEngine(slab_rows=4))
    assert got.meta["dataset_sha256"] == array_sha256(gamma)
    for a, b in zip(ref.planes, got.planes, strict=True):
        np.testing.assert_allclose(b.image, a.image, rtol=2e-5, atol=1e-6)


def test_a_mapped_gamma_pickles_as_a_read_one(rng, tmp_path):
    import pickle

    gamma = rng.random((4, 5, 6, 7), dtype=np.float32)
    g = load_dataset(write_h5(tmp_path / "g.h5", gamma), mmap=True, lazy=True).gamma
    back = pickle.loads(pickle.dumps(g))
    assert type(back) is ChunkedGamma
    np.testing.assert_array_equal(back[1:3], gamma[1:3])
    np.testing.assert_array_equal(np.asarray(g), gamma)


@pytest.mark.parametrize("aperture", [False, True])
def test_pieces_copied_by_several_threads_give_the_same_images(rng, tmp_path, cache,
                                                               monkeypatch, aperture):
    """Nothing to hash (a digest remembered, or none asked): the upload's pieces of one row are
    copied by UPLOAD_THREADS threads; the images equal a one-piece upload's bit for bit."""
    gamma = rng.random((13, 11, 9, 10), dtype=np.float32)
    path = write_h5(tmp_path / "g.h5", gamma)
    plan = clm_plan(aperture)
    whole = OpenCLEngine().prepare(Dataset.create(gamma, 0.013, 0.026), plan).apply(gamma)
    monkeypatch.setattr(opencl, "UPLOAD_PIECE_BYTES", 1)
    monkeypatch.setattr(opencl, "UPLOAD_THREADS", 3)
    ds = load_dataset(path, mmap=True, lazy=True)
    op = OpenCLEngine().prepare(ds, plan)
    for got in (op.apply(ds.gamma), op.apply(gamma)):
        for a, b in zip(whole, got, strict=True):
            np.testing.assert_array_equal(a, b)
