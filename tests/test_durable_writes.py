"""Durable, atomic writes (:mod:`cpi_cl.system.atomic`) and the writers that go through it.

The fsyncs are observed by wrapping ``os.fsync`` (the OS call, not our code): each call records
the inode it flushed, so that the order "file flushed, renamed, folder flushed" is checked on
the real files. Concurrency is forced with barriers on the rename, never with sleeps or timing.
"""

from __future__ import annotations

import contextlib
import errno
import os
import threading
from dataclasses import replace as dc_replace
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from cpi_cl.system import atomic
from cpi_cl.system.atomic import atomic_directory, atomic_path, atomic_write_text, temporary_name

REAL_FSYNC = os.fsync
REAL_REPLACE = os.replace


def _inode(path: Path) -> tuple[int, int]:
    st = os.stat(path)
    return st.st_dev, st.st_ino


class Journal:
    """Records every fsync (the inode flushed) and every rename, in order."""

    def __init__(self) -> None:
        self.events: list[tuple] = []
        self.lock = threading.Lock()

    def fsync(self, fd: int) -> None:
        st = os.fstat(fd)
        with self.lock:
            self.events.append(("fsync", (st.st_dev, st.st_ino)))
        REAL_FSYNC(fd)

    def replace(self, src, dst) -> None:
        ino = _inode(Path(src))
        REAL_REPLACE(src, dst)
        with self.lock:
            self.events.append(("replace", ino, Path(dst)))

    def index(self, event: tuple) -> int:
        return self.events.index(event)


@pytest.fixture
def journal():
    j = Journal()
    with mock.patch("os.fsync", wraps=j.fsync), mock.patch("os.replace", wraps=j.replace):
        yield j


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.rglob("*") if p.name.startswith("."))


# --- the atomic writer ---------------------------------------------------------------------
def test_atomic_path_fsyncs_the_file_before_the_rename_and_the_folder_after(tmp_path, journal):
    final = tmp_path / "result.bin"
    with atomic_path(final) as tmp:
        tmp.write_bytes(b"x" * 1000)
    assert final.read_bytes() == b"x" * 1000
    file_ino, dir_ino = _inode(final), _inode(tmp_path)
    renamed = next(i for i, e in enumerate(journal.events)
                   if e[0] == "replace" and e[2] == final)
    assert journal.events[renamed][1] == file_ino
    assert journal.index(("fsync", file_ino)) < renamed
    assert ("fsync", dir_ino) in journal.events[renamed + 1:]
    assert _hidden(tmp_path) == []


def test_atomic_directory_fsyncs_every_file_and_folder_then_the_parent(tmp_path, journal):
    final = tmp_path / "store.zarr"
    with atomic_directory(final) as tmp:
        (tmp / "a").mkdir()
        (tmp / "a" / "0.0").write_bytes(b"chunk")
        (tmp / ".zattrs").write_text("{}")
    renamed = next(i for i, e in enumerate(journal.events)
                   if e[0] == "replace" and e[2] == final)
    before = journal.events[:renamed]
    for p in (final / "a" / "0.0", final / ".zattrs", final / "a", final):
        assert ("fsync", _inode(p)) in before, p
    assert ("fsync", _inode(tmp_path)) in journal.events[renamed + 1:]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store.zarr"]


def test_atomic_directory_overwrite_replaces_the_folder_and_leaves_nothing_aside(tmp_path):
    final = tmp_path / "out.zarr"
    final.mkdir()
    (final / "old").write_text("old")
    with atomic_directory(final, overwrite=True) as tmp:
        (tmp / "new").write_text("new")
    assert sorted(p.name for p in final.iterdir()) == ["new"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.zarr"]


def test_replace_many_fsyncs_each_folder_once_after_the_renames(tmp_path, journal):
    src, dst = tmp_path / "src", tmp_path / "dst"
    src.mkdir()
    dst.mkdir()
    for k in range(3):
        atomic_write_text(src / f"{k}.txt", str(k))
    journal.events.clear()
    atomic.replace_many([(src / f"{k}.txt", dst / f"{k}.txt") for k in range(3)])
    assert [e[0] for e in journal.events] == ["replace"] * 3 + ["fsync"] * 2
    assert {e[1] for e in journal.events[3:]} == {_inode(src), _inode(dst)}
    assert [(dst / f"{k}.txt").read_text() for k in range(3)] == ["0", "1", "2"]


def test_temporary_names_are_unique_per_process_and_attempt(tmp_path):
    final = tmp_path / "tile.npy"
    names = {temporary_name(final) for _ in range(100)}
    assert len(names) == 100
    for n in names:
        assert n.parent == tmp_path and n.name.startswith(f".tile.npy.{os.getpid()}-")
        assert n.name.endswith(".part")


@pytest.mark.parametrize("where", ["writer", "fsync", "rename"])
def test_a_failed_write_leaves_the_old_file_and_no_temporary(tmp_path, where):
    final = tmp_path / "result.txt"
    final.write_text("old result")
    fail = OSError(errno.ENOSPC, "No space left on device")
    patches = {"fsync": mock.patch("os.fsync", side_effect=fail),
               "rename": mock.patch("os.replace", side_effect=fail)}
    with pytest.raises(OSError, match="No space"), patches.get(where, contextlib.nullcontext()):
        with atomic_path(final) as tmp:
            tmp.write_text("half a new res")
            if where == "writer":
                raise fail
    assert final.read_text() == "old result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.txt"]


def test_a_failed_folder_write_leaves_the_old_folder_and_no_temporary(tmp_path):
    final = tmp_path / "out.zarr"
    final.mkdir()
    (final / "old").write_text("old")
    real = os.replace
    calls = []

    def second_rename_fails(src, dst):  # the old folder moved aside, the new one refused
        calls.append(dst)
        if len(calls) == 2:
            raise OSError(errno.EIO, "I/O error")
        real(src, dst)

    with pytest.raises(OSError, match="I/O"), mock.patch("os.replace", second_rename_fails):
        with atomic_directory(final, overwrite=True) as tmp:
            (tmp / "new").write_text("new")
    assert len(calls) == 3  # aside, the refused one, back
    assert sorted(p.name for p in final.iterdir()) == ["old"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.zarr"]


def test_a_real_writer_failing_midway_keeps_the_old_stack(tmp_path):
    from cpi_cl.volumes.outputs import write_stack
    from cpi_cl.volumes.stack import Plane, Stack, load_stack_npz

    x = np.linspace(-1.0, 1.0, 8)
    stack = Stack([Plane(z=0.0, alpha=1.0, beta=0.0, image=np.ones((8, 8), np.float32), x=x,
                         y=x)], meta={})
    final = tmp_path / "stack.npz"
    write_stack(final, stack)
    before = final.read_bytes()

    def savez_then_disk_full(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise OSError(errno.ENOSPC, "No space left on device")

    with mock.patch("cpi_cl.volumes.stack.np.savez", savez_then_disk_full), \
            pytest.raises(OSError, match="No space"):
        write_stack(final, stack, overwrite=True)
    assert final.read_bytes() == before
    assert len(load_stack_npz(final)) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stack.npz"]


def test_results_manifest_and_files_are_written_durably(tmp_path, journal):
    from cpi_cl.volumes.results import MANIFEST, write_results
    from cpi_cl.volumes.stack import Plane, Stack

    x = np.linspace(-1.0, 1.0, 16)
    rng = np.random.default_rng(3)
    stack = Stack([Plane(z=float(k), alpha=1.0, beta=0.0,
                         image=rng.random((16, 16), dtype=np.float32), x=x, y=x)
                   for k in range(3)], meta={})
    folder = tmp_path / "attempt-1"
    manifest = write_results(stack, folder)
    flushed = {e[1] for e in journal.events if e[0] == "fsync"}
    for name in [*manifest["files"], MANIFEST]:
        assert _inode(folder / name) in flushed, name
    assert _inode(folder) in flushed
    assert _hidden(folder) == []


# --- two attempts of one distributed task at once ------------------------------------------
@pytest.fixture
def tile_job(tmp_path):
    from cpi_cl.correlation.sources import ArraySource
    from cpi_cl.distributed.tiles import TileJob, tile_bounds
    from cpi_cl.model.layout import Binning, Roi, resolve_layout

    rng = np.random.default_rng(11)
    n = 48
    s = 1.0 + 0.05 * rng.standard_normal((n, 1, 1))
    stack = rng.poisson(60.0 * s * (1 + 0.2 * rng.random((6, 14)))).astype(np.uint16)
    np.save(tmp_path / "frames.npy", stack)
    src = ArraySource(stack)
    la = resolve_layout("a", src, Roi(0, 0, 7, 6), Binning(1, 1))
    lb = resolve_layout("b", src, Roi(7, 0, 7, 6), Binning(1, 1))
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    job = TileJob(str(tmp_path / "frames.npy"), None, la, lb, str(scratch),
                  str(tmp_path / "gamma.h5"), n, path="numpy")
    (tile,) = tile_bounds(la.shape[0], lb.shape[0], la.shape[0], lb.shape[0])  # one tile
    return job, tile, [(0, 20), (20, n)]


def _two_attempts_at_once(task, target: Path, *args) -> list:
    """Run ``task(*args)`` in two threads started together; both renames onto ``target`` wait
    until both attempts reached them, so the two attempts are in flight at the same time."""
    start = threading.Barrier(2, timeout=60)
    at_rename = threading.Barrier(2, timeout=60)
    real = os.replace
    results: list = [None, None]
    errors: list[BaseException] = []

    def rename(src, dst):
        if Path(dst) == target:
            at_rename.wait()
        real(src, dst)

    def attempt(k: int) -> None:
        try:
            start.wait()
            results[k] = task(*args)
        except BaseException as exc:
            errors.append(exc)
            at_rename.abort()

    with mock.patch("os.replace", rename):
        threads = [threading.Thread(target=attempt, args=(k,)) for k in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    if errors:
        raise errors[0]
    return results


def _scratch_files(job) -> list[str]:
    return sorted(p.name for p in Path(job.scratch).iterdir())


def test_two_attempts_of_a_tile_at_once_leave_one_whole_tile(tile_job, tmp_path):
    from cpi_cl.correlation.h5file import read_result
    from cpi_cl.correlation.partial import correlate_range, save_partial
    from cpi_cl.correlation.sources import ArraySource
    from cpi_cl.distributed.tiles import (
        _tile_name,
        assemble_tiles,
        finish_tile,
        tile_layouts,
    )

    job, tile, ranges = tile_job
    ta, tb = tile_layouts(job, tile)
    src = ArraySource(np.load(job.frames_a))
    parts = []
    for f0, f1 in ranges:
        out = Path(job.scratch) / f"{_tile_name(tile)}-frames-{f0:09d}-{f1:09d}.npz"
        save_partial(out, correlate_range(src, None, ta, tb, f0, f1, path="numpy"))
        parts.append({"partial": str(out), "start": f0, "stop": f1})
    target = Path(job.scratch) / f"{_tile_name(tile)}.npy"

    first, second = _two_attempts_at_once(finish_tile, target, job, tile, parts)
    assert first["gamma"] == second["gamma"] == str(target)
    # the same task run once, alone, in another scratch folder
    alone = tmp_path / "alone"
    alone.mkdir()
    single = finish_tile(dc_replace(job, scratch=str(alone)), tile, parts)
    assert Path(single["gamma"]).read_bytes() == target.read_bytes()
    np.testing.assert_array_equal(np.load(target), np.load(single["gamma"]))
    assert not [n for n in _scratch_files(job) if n.startswith(".")]

    # the assembling task reads the tile written by the two attempts
    assemble_tiles(job, [first], {})
    np.testing.assert_array_equal(read_result(job.output).gamma, np.load(single["gamma"]))
    assert not Path(job.scratch).exists()
    assert not [p.name for p in Path(job.output).parent.iterdir() if p.name.startswith(".")]


def test_two_attempts_of_a_frame_range_at_once_leave_one_whole_partial(tile_job):
    from cpi_cl.correlation.partial import load_partial
    from cpi_cl.distributed.tiles import _tile_name, correlate_tile_range

    job, tile, ranges = tile_job
    f0, f1 = ranges[1]
    target = Path(job.scratch) / f"{_tile_name(tile)}-frames-{f0:09d}-{f1:09d}.npz"
    first, second = _two_attempts_at_once(correlate_tile_range, target, job, tile, f0, f1)
    assert not first["reused"] and not second["reused"]
    got = load_partial(target)
    assert (got.start, got.stop) == (f0, f1)
    assert correlate_tile_range(job, tile, f0, f1)["reused"]
    assert _scratch_files(job) == [target.name]


def test_two_attempts_of_the_frame_sums_at_once_leave_one_whole_file(tile_job):
    from cpi_cl.distributed.tiles import frame_sums_range

    job, _, ranges = tile_job
    job = dc_replace(job, differential=True)
    f0, f1 = ranges[0]
    target = Path(job.scratch) / f"sums-frames-{f0:09d}-{f1:09d}.npy"
    first, second = _two_attempts_at_once(frame_sums_range, target, job, f0, f1)
    assert not first["reused"] and not second["reused"]
    sums = np.load(target)
    assert sums.shape == (2, f1 - f0)
    assert frame_sums_range(job, f0, f1)["reused"]
    assert _scratch_files(job) == [target.name]
