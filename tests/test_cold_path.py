"""The cold path: host work kept on disk between processes, never trusted.

A second process refocusing the same geometry loads the sparse weights and the stage-1
operators from the on-disk cache (:mod:`cpi_cl.system.diskcache`) and gets the same images; a cache
entry that is corrupt, truncated or crafted to point outside the device buffers is ignored.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cpi_cl.engines import opencl
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.files.dataset import Dataset, save_dataset_npz
from cpi_cl.model import sampling
from cpi_cl.model.optics import CorrelationLightFieldMicroscope, plan_from_model
from cpi_cl.refocus import refocus_stack
from cpi_cl.system import diskcache


@pytest.fixture
def cache(tmp_path, monkeypatch) -> Path:
    folder = tmp_path / "cache"
    monkeypatch.setenv("CPI_CL_CACHE_DIR", str(folder))
    monkeypatch.delenv("CPI_CL_DISK_CACHE", raising=False)
    new_process()
    yield folder
    new_process()


def new_process() -> None:
    """What a fresh process starts with: no operator in the in-memory cache."""
    with sampling._CACHE_LOCK:
        sampling._CACHE.clear()


def clm_case(rng, aperture: bool = False):
    gamma = rng.random((13, 11, 9, 10), dtype=np.float32)
    ds = Dataset.create(gamma, 0.013, 0.026, unit="mm")
    model = CorrelationLightFieldMicroscope(30.0, 4.2, 0.32)
    plan = plan_from_model(model, np.linspace(28.0, 30.0, 6), transform="aperture",
                           aperture_radius=0.05 if aperture else None)
    return ds, plan


def images(ds, plan) -> list[np.ndarray]:
    return [p.image for p in refocus_stack(ds, plan, OpenCLEngine()).planes]


def entries(folder: Path, namespace: str) -> list[Path]:
    d = folder / namespace
    return sorted(d.glob("*.bin")) if d.is_dir() else []


@pytest.mark.parametrize("aperture", [False, True])
def test_second_process_loads_the_operators_and_gets_the_same_images(rng, cache, aperture):
    ds, plan = clm_case(rng, aperture)
    cold = images(ds, plan)
    weights = entries(cache, sampling.DISK_NAMESPACE)
    assert weights and entries(cache, opencl.DISK_NAMESPACE)
    stamps = {p: p.stat().st_mtime_ns for p in weights}
    new_process()
    warm = images(ds, plan)
    assert {p: p.stat().st_mtime_ns for p in entries(cache, sampling.DISK_NAMESPACE)} == stamps
    for a, b in zip(cold, warm, strict=True):
        np.testing.assert_array_equal(a, b)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("CPI_CL_DISK_CACHE", "0")
        new_process()
        for a, b in zip(cold, images(ds, plan), strict=True):
            np.testing.assert_array_equal(a, b)


def test_loaded_weights_equal_built_ones(rng, cache):
    ds, plan = clm_case(rng)
    from cpi_cl.model.planes import plan_layouts

    lay = plan_layouts(ds, plan)[2]
    args = (lay.gy, ds.axis_a("y"), ds.axis_b("y"), "linear")
    sampling.cached_axis_weights(*args)
    new_process()
    loaded = sampling.cached_axis_weights(*args)
    built = sampling.axis_weights(*args)
    assert loaded.key
    for name in ("row_ptr", "ia", "ib", "weight"):
        a, b = getattr(loaded, name), getattr(built, name)
        assert a.dtype == b.dtype
        np.testing.assert_array_equal(a, b)
    assert loaded.n_samples == built.n_samples


@pytest.mark.parametrize("damage", ["truncate", "flip", "garbage", "empty"])
def test_a_corrupt_entry_is_ignored_and_replaced(rng, cache, damage):
    ds, plan = clm_case(rng)
    reference = images(ds, plan)
    files = entries(cache, sampling.DISK_NAMESPACE) + entries(cache, opencl.DISK_NAMESPACE)
    assert len(files) >= 2
    for p in files:
        data = bytearray(p.read_bytes())
        if damage == "truncate":
            data = data[: len(data) // 2]
        elif damage == "flip":
            data[-9] ^= 0x40  # in the payload: the digest no longer matches
        elif damage == "garbage":
            data = bytearray(os.urandom(len(data)))
        else:
            data = bytearray()
        p.write_bytes(bytes(data))
    new_process()
    for a, b in zip(reference, images(ds, plan), strict=True):
        np.testing.assert_array_equal(a, b)
    for p in files:  # rebuilt and stored again
        assert p.stat().st_size > 100


def test_a_well_formed_entry_that_reads_outside_gamma_is_refused(rng, cache):
    """An entry with a valid digest (say, written by another user into a shared cache folder)
    whose stage-1 indices point past Gamma is not used: the bounds are checked on load."""
    ds, plan = clm_case(rng)
    reference = images(ds, plan)
    (path,) = entries(cache, opencl.DISK_NAMESPACE)
    (key,) = {_key_of(path)}
    z = diskcache.load(opencl.DISK_NAMESPACE, key)
    assert z is not None
    z = {k: v.copy() for k, v in z.items()}
    z["y_index"][-1] = np.int32(2**31 - 1)
    diskcache.store(opencl.DISK_NAMESPACE, key, z)
    assert diskcache.load(opencl.DISK_NAMESPACE, key)["y_index"][-1] == 2**31 - 1
    new_process()
    for a, b in zip(reference, images(ds, plan), strict=True):
        np.testing.assert_array_equal(a, b)


def test_a_weights_entry_with_indices_off_the_detector_is_refused(rng, cache):
    ds, plan = clm_case(rng)
    from cpi_cl.model.planes import plan_layouts

    lay = plan_layouts(ds, plan)[0]
    args = (lay.gx, ds.axis_a("x"), ds.axis_b("x"), "linear")
    op = sampling.cached_axis_weights(*args)
    z = diskcache.load(sampling.DISK_NAMESPACE, op.key)
    z = {k: v.copy() for k, v in z.items()}
    z["ib"][0] = ds.axis_b("x").n  # one past the last pixel
    diskcache.store(sampling.DISK_NAMESPACE, op.key, z)
    new_process()
    again = sampling.cached_axis_weights(*args)
    np.testing.assert_array_equal(again.ib, op.ib)


def _key_of(path: Path) -> str:
    import json

    data = path.read_bytes()
    n = int.from_bytes(data[len(diskcache.MAGIC) : len(diskcache.MAGIC) + 4], "little")
    return json.loads(data[len(diskcache.MAGIC) + 4 : len(diskcache.MAGIC) + 4 + n])["key"]


def test_store_and_load_round_trip_and_key_check(cache):
    arrays = {"a": np.arange(5, dtype=np.int16), "s": np.asarray(7, np.int64),
              "m": np.ones((2, 3), np.float32)}
    diskcache.store("t", "k1", arrays)
    got = diskcache.load("t", "k1")
    assert set(got) == set(arrays)
    for k, v in arrays.items():
        assert got[k].dtype == v.dtype and got[k].shape == v.shape
        np.testing.assert_array_equal(got[k], v)
    got["a"][0] = 9  # writable
    assert diskcache.load("t", "k2") is None
    # an entry renamed onto another key's name is not that key's
    src = cache / "t" / f"{diskcache.key_digest('k1')}.bin"
    src.rename(cache / "t" / f"{diskcache.key_digest('k2')}.bin")
    assert diskcache.load("t", "k2") is None


def test_a_namespace_is_trimmed_oldest_first(cache, monkeypatch):
    monkeypatch.setattr(diskcache, "MAX_NAMESPACE_BYTES", 3000)
    for k in range(5):
        diskcache.store("t", f"k{k}", {"a": np.zeros(200, np.float32)})  # ~1 KB each
        path = cache / "t" / f"{diskcache.key_digest(f'k{k}')}.bin"
        os.utime(path, ns=(k * 10**9, k * 10**9))  # distinct ages on coarse clocks
    kept = [k for k in range(5) if diskcache.load("t", f"k{k}") is not None]
    assert kept == [3, 4] or kept == [2, 3, 4]
    assert sum(p.stat().st_size for p in (cache / "t").iterdir()) <= 3000


def test_an_unwritable_cache_folder_costs_nothing_but_time(rng, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("CPI_CL_CACHE_DIR", str(blocker / "cache"))
    new_process()
    ds, plan = clm_case(rng)
    assert len(images(ds, plan)) == 6
    new_process()


def test_cli_twice_same_output(rng, tmp_path):
    """Two real ``cpi-cl refocus`` processes sharing a cache folder write the same stack as
    one with the cache off."""
    ds, _ = clm_case(rng)
    data = save_dataset_npz(tmp_path / "d.npz", ds)
    env = {**os.environ, "CPI_CL_CACHE_DIR": str(tmp_path / "cache")}
    exe = str(Path(sys.executable).parent / "cpi-cl")
    outs = []
    for k, extra in enumerate(({}, {}, {"CPI_CL_DISK_CACHE": "0"})):
        out = tmp_path / f"o{k}.npz"
        subprocess.run([exe, "refocus", str(data), "-o", str(out),
                        "--optics", "clm", "--f", "30", "--ma", "4.2", "--mb", "0.32",
                        "--z-range", "28", "30", "0.4", "--quiet"],
                       env={**env, **extra}, check=True, timeout=300)
        with np.load(out) as z:
            outs.append({k: z[k] for k in z.files})
    assert entries(tmp_path / "cache", opencl.DISK_NAMESPACE)
    for other in outs[1:]:
        assert set(other) == set(outs[0])
        for name, v in outs[0].items():
            if v.dtype.kind == "f":
                np.testing.assert_array_equal(v, other[name])


# --- Gamma mapped from the HDF5 file instead of read (no second copy in the process) ----------
def write_h5(path: Path, gamma: np.ndarray, **create) -> Path:
    import h5py

    with h5py.File(path, "w") as f:
        f.create_dataset("gamma", data=gamma, **create)
        f.attrs["pitch_a"] = 0.013
        f.attrs["pitch_b"] = 0.026
        f.attrs["unit"] = "mm"
    return path


def test_a_mapped_gamma_is_the_file_s_and_read_only(rng, tmp_path):
    from cpi_cl.files.dataset import load_dataset

    gamma = rng.random((7, 6, 5, 9), dtype=np.float32)
    path = write_h5(tmp_path / "g.h5", gamma)
    mapped, read = load_dataset(path, mmap=True), load_dataset(path)
    np.testing.assert_array_equal(mapped.gamma, gamma)
    assert not mapped.gamma.flags.writeable and read.gamma.flags.writeable
    assert "sha256" in mapped.__dict__  # hashed in the load's one pass over the file
    assert mapped.sha256 == read.sha256
    assert (mapped.pitch_a, mapped.pitch_b, mapped.unit) == (read.pitch_a, read.pitch_b, read.unit)


@pytest.mark.parametrize("create", [dict(chunks=(1, 5, 6, 7)), dict(compression="gzip"),
                                    dict(dtype=">f4"), dict(dtype="<f8")])
def test_layouts_that_cannot_be_mapped_are_read(rng, tmp_path, create):
    from cpi_cl.files.dataset import load_dataset

    gamma = rng.random((4, 5, 6, 7), dtype=np.float32)
    ds = load_dataset(write_h5(tmp_path / "g.h5", gamma, **create), mmap=True)
    assert ds.gamma.flags.writeable  # a copy in memory, as without mmap
    np.testing.assert_array_equal(ds.gamma, gamma)


def test_a_mapped_gamma_with_nan_is_refused(rng, tmp_path):
    from cpi_cl.errors import DatasetError
    from cpi_cl.files.dataset import load_dataset

    gamma = rng.random((4, 5, 6, 7), dtype=np.float32)
    gamma[3, 4, 5, 6] = np.nan
    with pytest.raises(DatasetError, match="NaN or Inf"):
        load_dataset(write_h5(tmp_path / "g.h5", gamma), mmap=True)


@pytest.mark.parametrize("aperture", [False, True])
def test_refocusing_a_mapped_gamma_gives_the_same_images(rng, tmp_path, cache, aperture):
    from cpi_cl.files.dataset import load_dataset

    ds, plan = clm_case(rng, aperture)
    path = write_h5(tmp_path / "g.h5", ds.gamma)
    mapped = load_dataset(path, mmap=True)
    for a, b in zip(images(ds, plan), images(mapped, plan), strict=True):
        np.testing.assert_array_equal(a, b)


def test_passes_over_a_mapped_gamma_keep_little_of_it_resident(rng, tmp_path):
    """Loading (the finiteness pass) and hashing a 256 MiB mapped Gamma leave its pages in the
    page cache, not in the process: resident memory grows by well under the size of Gamma (a
    read, as before, grows by all of it). Measured in a fresh process."""
    import h5py

    path = tmp_path / "big.h5"
    with h5py.File(path, "w") as f:
        d = f.create_dataset("gamma", shape=(64, 64, 128, 128), dtype=np.float32)
        for ya in range(64):
            d[ya] = rng.random((64, 128, 128), dtype=np.float32)
        f.attrs["pitch_a"] = 0.013
        f.attrs["pitch_b"] = 0.026
    code = (
        "import sys\n"
        "from cpi_cl.files.dataset import load_dataset\n"
        "def hwm():\n"
        "    for line in open('/proc/self/status'):\n"
        "        if line.startswith('VmHWM:'):\n"
        "            return int(line.split()[1]) << 10\n"
        "before = hwm()\n"
        "ds = load_dataset(sys.argv[1], mmap=sys.argv[2] == 'map')\n"
        "ds.sha256\n"
        "print(hwm() - before)\n"
    )
    grown = {}
    for how in ("map", "read"):
        out = subprocess.run([sys.executable, "-c", code, str(path), how], capture_output=True,
                             text=True, check=True, timeout=300)
        grown[how] = int(out.stdout.split()[-1])
    size = 64 * 64 * 128 * 128 * 4
    assert grown["read"] > 0.9 * size  # the measurement sees a copy when there is one
    assert grown["map"] < 0.5 * size, grown


def test_a_callers_copy_on_write_map_keeps_its_changes(rng, tmp_path, cache):
    """Only maps the loader made are released: a caller's ``np.memmap(mode="c")`` Gamma with
    changes in memory is refocused (and hashed) with those changes, and keeps them."""
    ds, plan = clm_case(rng)
    raw = tmp_path / "g.f32"
    ds.gamma.tofile(raw)
    cow = np.memmap(raw, dtype=np.float32, mode="c", shape=ds.gamma.shape)
    cow[...] = cow * 2 + 1  # in memory only
    changed = Dataset.create(cow, ds.pitch_a, ds.pitch_b, unit="mm")
    expected = Dataset.create(np.asarray(ds.gamma) * 2 + 1, ds.pitch_a, ds.pitch_b, unit="mm")
    assert changed.sha256 == expected.sha256
    for a, b in zip(images(changed, plan), images(expected, plan), strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(cow, np.asarray(ds.gamma) * 2 + 1)
