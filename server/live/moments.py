"""The moments of one live acquisition: two interleaved halves, their checkpoint, the final Gamma.

Frames are numbered from 0 in the order they were acknowledged. Frame ``k`` belongs to block
``k // noise_block``; blocks of even index go to the *even* half, odd ones to the *odd* half.
Each half accumulates exactly what ``cpi-cl correlate`` accumulates (a
:class:`~cpi_cl.correlation.Correlator`: float32 centred co-moment ``M [P_A, P_B]``, float64
means, Chan et al. merging), so

* Gamma of all frames is the two halves merged (:func:`~cpi_cl.correlation.moments.merge_states`,
  exact up to float32 rounding of ``M``) and finished as ``correlate`` finishes it;
* the difference of the two halves' Gamma estimates the noise: with ``Gamma ~ (Gamma_e +
  Gamma_o) / 2`` the noise of Gamma is ``~ |Gamma_e - Gamma_o| / 2`` (interleaved blocks keep
  slow drifts out of the difference).

1-bit frames (``binary=True``: bit-packed rows, the layouts' ``packed``) are counted by a
:class:`~cpi_cl.correlation.binary.BinaryCorrelator` per half instead: each half holds exact
integer co-occurrence counts ``C``, per-pixel counts ``S_A``, ``S_B`` (int64, binned) and ``n``,
the checkpoint stores those integers, and Gamma of all frames comes from the halves' counts
added as integers and divided once (:func:`~cpi_cl.correlation.binary.gamma_from_counts`, what
``cpi-cl correlate`` does for bit-packed input): no float32 merge, so the live Gamma is the
float64 definition rounded once whatever the block sizes, checkpoints and restarts were.

A half is the moments restored from the last checkpoint (``base``: ``M`` and its
:class:`~cpi_cl.correlation.moments.MomentState`) plus a live ``Correlator`` of the frames
added since this process started; a snapshot merges the two. The checkpoint
(``moments.npz`` in the acquisition's folder, written atomically with :mod:`cpi_cl.system.atomic`)
holds both halves, the frame count and the per-frame sums. It is written every so often (it is
two Gamma-sized arrays); in between, every block is appended to the journal ``frames.log``
(its raw bytes, frame offset and CRC-32) and fsynced before it is acknowledged. A restart
loads the checkpoint and replays the journal's blocks after it (a torn last record, from a
crash in the middle of an append, is cut off: that block was never acknowledged), so an
acknowledged frame survives a killed server and none is counted twice.
"""

from __future__ import annotations

import copy
import json
import os
import struct
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path

import numpy as np

from cpi_cl.correlation import Correlator, DetectorLayout
from cpi_cl.correlation.moments import MomentState, finalize_inplace, merge_states
from cpi_cl.correlation.partial import PartialMoments, finalize_partial
from cpi_cl.errors import CPIError
from cpi_cl.system.atomic import atomic_path

CHECKPOINT = "moments.npz"
JOURNAL = "frames.log"
FORMAT = "cpi-cl-live-moments/1"
#: a journal record: magic, offset of its first frame, frames, CRC-32 and bytes of the body
RECORD = struct.Struct("<8sQQIQ")
MAGIC = b"CPILIVE1"
Decode = Callable[[bytes], tuple[np.ndarray, np.ndarray]]


Counts = tuple[np.ndarray, np.ndarray, np.ndarray, int]  #: binary (C, S_A, S_B, n), int64
#: frames a half collects before one product: a product of K frames reads and writes the whole
#: co-moment once whatever K (1.7 GB at the CLM size), so a product per pushed block (a block's
#: half: 128 frames) spent a fifth of the ingest on memory traffic; the journal holds the
#: frames collected meanwhile, and every read of the moments merges them first
MERGE_FRAMES = 1024


class _Half:
    """One half's moments: restored ``base`` (or None) plus a live Correlator (lazily made).
    ``binary``: ``base`` is :data:`Counts` and the correlator a ``BinaryCorrelator``."""

    def __init__(self, la: DetectorLayout, lb: DetectorLayout, dtype: np.dtype, path: str,
                 base=None, binary: bool = False) -> None:
        self.la, self.lb, self.dtype, self.path = la, lb, dtype, path
        self.base = base
        self.binary = binary
        self.corr = None
        #: frames added but not merged yet (:data:`MERGE_FRAMES`), in order
        self._pending: list[tuple[np.ndarray, np.ndarray | None]] = []
        self._pending_n = 0

    @property
    def n(self) -> int:
        base = 0 if self.base is None else (self.base[3] if self.binary else self.base[1].n)
        return base + (0 if self.corr is None else self.corr.state.n) + self._pending_n

    def add(self, a: np.ndarray, b: np.ndarray | None) -> None:
        """Frames of both detectors (``b=None``: both are ROIs of ``a``'s sensor); merged
        once :data:`MERGE_FRAMES` (or the correlator's chunk) are collected, or when read."""
        if a.shape[0] == 0:
            return
        if self.corr is None:  # its memory plan refuses an acquisition that cannot fit, now
            if self.binary:
                from cpi_cl.correlation.binary import BinaryCorrelator

                self.corr = BinaryCorrelator(self.la, self.lb, np.uint8, np.uint8)
            else:
                self.corr = Correlator(self.la, self.lb, self.dtype, self.dtype, path=self.path)
        self._pending.append((a, b))
        self._pending_n += a.shape[0]
        if self._pending_n >= min(MERGE_FRAMES,
                                  getattr(self.corr, "chunk_frames", None) or MERGE_FRAMES):
            self.merge()

    def merge(self) -> None:
        """Merge the frames collected so far into the correlator."""
        if not self._pending:
            return
        parts, self._pending, self._pending_n = self._pending, [], 0
        a = parts[0][0] if len(parts) == 1 else np.concatenate([p[0] for p in parts])
        b = None if parts[0][1] is None else (
            parts[0][1] if len(parts) == 1 else np.concatenate([p[1] for p in parts]))
        self.corr.update(a, b)

    def counts(self) -> Counts:
        """Binary halves: exact int64 ``(C [P_A, P_B], S_A [P_A], S_B [P_B], n)`` (copies)."""
        self.merge()
        pa, pb = self.la.n_pix, self.lb.n_pix
        if self.base is None:
            c, sa, sb, n = (np.zeros((pa, pb), np.int64), np.zeros(pa, np.int64),
                            np.zeros(pb, np.int64), 0)
        else:
            c, sa, sb, n = (self.base[0].astype(np.int64), self.base[1].copy(),
                            self.base[2].copy(), self.base[3])
        if self.corr is not None and self.corr.state.n:
            dc, dsa, dsb = self.corr.counts()
            c += dc
            sa += dsa
            sb += dsb
            n += self.corr.state.n
        return c, sa, sb, n

    def _live_m(self) -> np.ndarray:
        """The live correlator's ``M``: the host accumulator's own array (read, not copied:
        the caller holds the acquisition's lock), else a copy read back from the device."""
        m = getattr(self.corr.acc, "m", None)
        if isinstance(m, np.ndarray) and m.shape == (self.la.n_pix, self.lb.n_pix):
            return m
        return self.corr.acc.comoment(copy=True)

    def snapshot(self, out: np.ndarray | None = None) -> tuple[np.ndarray, MomentState]:
        """A copy of the co-moment ``M`` (float32; written into ``out`` when given, a reused
        buffer: a fresh Gamma-sized array costs a page fault per 4 KiB, seconds at the CLM
        size) and the state of this half's frames."""
        self.merge()
        pa, pb = self.la.n_pix, self.lb.n_pix
        if self.binary:
            return moments_of_counts(self.counts(), self.la, self.lb)
        live = self.corr is not None and self.corr.state.n > 0
        if self.base is None:
            s = MomentState(pa, pb)
            if out is None:
                return (self.corr.acc.comoment(copy=True), copy.deepcopy(self.corr.state)) \
                    if live else (np.zeros((pa, pb), dtype=np.float32), s)
            if not live:
                out[...] = 0
                return out, s
            np.copyto(out, self._live_m())
            return out, copy.deepcopy(self.corr.state)
        if out is None:
            m = self.base[0].copy()
        else:
            m = out
            np.copyto(m, self.base[0])
        s = copy.deepcopy(self.base[1])
        if live:
            merge_states(m, s, self._live_m(), copy.deepcopy(self.corr.state))
        return m, s

    def close(self) -> None:
        self._pending, self._pending_n = [], 0
        if self.corr is not None:
            self.corr.close()
            self.corr = None


def moments_of_counts(counts: Counts, la: DetectorLayout, lb: DetectorLayout
                      ) -> tuple[np.ndarray, MomentState]:
    """``M`` (float32, the exact int64 numerator divided once) and the state (exact means) of
    binary counts, as ``BinaryCorrelator.result`` forms them; zeros for no frames."""
    from cpi_cl.correlation.binary import gamma_from_counts

    c, sa, sb, n = counts
    s = MomentState(la.n_pix, lb.n_pix)
    if n == 0:
        return np.zeros((la.n_pix, lb.n_pix), np.float32), s
    s.n = n
    s.mean_a = sa * (la.scale / n)
    s.mean_b = sb * (lb.scale / n)
    m = gamma_from_counts(c, sa, sb, n, 1, dtype=np.float32,
                          divisor=n / (la.scale * lb.scale),
                          bins=la.by * la.bx * lb.by * lb.bx)
    return m, s


class Snapshot:
    """Copies of both halves' moments at ``n`` frames, and the per-frame sums so far.
    ``counts``: binary acquisitions' exact counts of all frames (:data:`Counts`), else None.

    A binary snapshot is taken as the halves' counts alone (``half_counts``, copied under the
    acquisition's lock); their sum and the halves' moments are formed on first use, after
    the lock is released (seconds at 128 x 128 detectors)."""

    def __init__(self, n: int, even: tuple[np.ndarray, MomentState] | None,
                 odd: tuple[np.ndarray, MomentState] | None, frame_sums_a: np.ndarray,
                 frame_sums_b: np.ndarray, counts: Counts | None = None,
                 layouts: tuple[DetectorLayout, DetectorLayout] | None = None,
                 half_counts: tuple[Counts, Counts] | None = None) -> None:
        self.n = n
        self._even, self._odd, self._counts = even, odd, counts
        self.frame_sums_a, self.frame_sums_b = frame_sums_a, frame_sums_b
        self.layouts = layouts
        self._half_counts = half_counts

    def _resolve(self) -> None:
        if self._half_counts is None:
            return
        (ce, co), self._half_counts = self._half_counts, None
        self._counts = (ce[0] + co[0], ce[1] + co[1], ce[2] + co[2], ce[3] + co[3])
        self._even = moments_of_counts(ce, *self.layouts)
        self._odd = moments_of_counts(co, *self.layouts)

    @property
    def even(self) -> tuple[np.ndarray, MomentState]:
        self._resolve()
        return self._even

    @property
    def odd(self) -> tuple[np.ndarray, MomentState]:
        self._resolve()
        return self._odd

    @property
    def counts(self) -> Counts | None:
        self._resolve()
        return self._counts

    def merged(self) -> tuple[np.ndarray, MomentState]:
        """``M`` and the state of all frames (the halves merged; consumes ``even``). Binary:
        from the exact total counts (the halves are left as they are)."""
        if self.counts is not None:
            return moments_of_counts(self.counts, *self.layouts)
        m, s = self.even
        merge_states(m, s, *self.odd)
        return m, s

    def total(self, out: np.ndarray | None = None) -> tuple[np.ndarray, MomentState]:
        """As :meth:`merged`, leaving both halves intact (into ``out`` when given)."""
        if self.counts is not None:
            return self.merged()
        if out is None:
            m = self.even[0].copy()
        else:
            m = out
            np.copyto(m, self.even[0])
        s = copy.deepcopy(self.even[1])
        merge_states(m, s, *self.odd)
        return m, s


class Moments:
    """The running moments of one acquisition (see the module docstring). Not thread-safe:
    the owner serialises :meth:`add`, :meth:`snapshot` and :meth:`checkpoint`."""

    def __init__(self, la: DetectorLayout, lb: DetectorLayout, dtype, noise_block: int,
                 path: str = "auto") -> None:
        self.la, self.lb = la, lb
        self.dtype = np.dtype(dtype)
        self.noise_block = int(noise_block)
        self.path = path
        self.binary = la.packed and lb.packed
        self.halves = (_Half(la, lb, self.dtype, path, binary=self.binary),
                       _Half(la, lb, self.dtype, path, binary=self.binary))
        self.n = 0
        self._sums_a: list[np.ndarray] = []
        self._sums_b: list[np.ndarray] = []

    def add(self, a: np.ndarray, b: np.ndarray) -> None:
        """Frames ``[n, n + len(a))``: storage dtype, full sensors ``[N, (h,) w]`` (bit-packed
        rows for binary layouts); ``b is a``: both detectors are ROIs of one sensor's frames."""
        k = self.n + np.arange(a.shape[0])
        odd = (k // self.noise_block) % 2 == 1
        _, sums_a = self.la.sums(self.la.pixels(a))
        _, sums_b = self.lb.sums(self.lb.pixels(b))
        one = b is a
        for half, sel in zip(self.halves, (~odd, odd), strict=True):
            if sel.all():
                half.add(a, None if one else b)
            elif sel.any():
                idx = np.flatnonzero(sel)
                half.add(np.take(a, idx, axis=0), None if one else np.take(b, idx, axis=0))
        self._sums_a.append(sums_a)
        self._sums_b.append(sums_b)
        self.n += a.shape[0]

    def frame_sums(self) -> tuple[np.ndarray, np.ndarray]:
        if len(self._sums_a) > 1:
            self._sums_a = [np.concatenate(self._sums_a)]
            self._sums_b = [np.concatenate(self._sums_b)]
        if not self._sums_a:
            return np.zeros(0), np.zeros(0)
        return self._sums_a[0].copy(), self._sums_b[0].copy()

    def snapshot(self, out: tuple[np.ndarray, np.ndarray] | None = None) -> Snapshot:
        """Copies of both halves (into the buffers ``out = (even, odd)`` when given; binary
        acquisitions ignore them) and the frame sums."""
        sa, sb = self.frame_sums()
        if not self.binary:
            oe, oo = (None, None) if out is None else out
            return Snapshot(self.n, self.halves[0].snapshot(oe), self.halves[1].snapshot(oo),
                            sa, sb)
        return Snapshot(self.n, None, None, sa, sb, layouts=(self.la, self.lb),
                        half_counts=(self.halves[0].counts(), self.halves[1].counts()))

    def half_counts(self) -> tuple[Counts, Counts]:
        """Binary acquisitions: both halves' exact counts (even, odd)."""
        return self.halves[0].counts(), self.halves[1].counts()

    # -- journal -----------------------------------------------------------------------------
    @staticmethod
    def journal_bytes(folder: Path) -> int:
        try:
            return os.path.getsize(folder / JOURNAL)
        except FileNotFoundError:
            return 0

    def journal(self, folder: Path, body: bytes | bytearray, n_frames: int) -> int:
        """Append the block of frames ``[n, n + n_frames)`` to the journal and fsync it;
        returns the journal's size before (:meth:`unjournal` cuts it back there)."""
        path = folder / JOURNAL
        before = self.journal_bytes(folder)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        try:
            head = RECORD.pack(MAGIC, self.n, n_frames, zlib.crc32(body), len(body))
            for part in (memoryview(head), memoryview(body)):
                while part:
                    part = part[os.write(fd, part):]
            os.fsync(fd)
        except BaseException:
            os.ftruncate(fd, before)
            raise
        finally:
            os.close(fd)
        return before

    @staticmethod
    def unjournal(folder: Path, size: int) -> None:
        """Cut the journal back to ``size`` bytes (a block that was not acknowledged)."""
        try:
            os.truncate(folder / JOURNAL, size)
        except FileNotFoundError:
            pass

    def replay(self, folder: Path, decode: Decode) -> int:
        """Add the journal's blocks after the checkpoint; a torn or corrupt tail is cut off.
        Returns the frames replayed."""
        path = folder / JOURNAL
        if not path.exists():
            return 0
        replayed, good = 0, 0
        with open(path, "rb") as fh:
            while True:
                head = fh.read(RECORD.size)
                if len(head) < RECORD.size:
                    break
                magic, offset, n, crc, size = RECORD.unpack(head)
                body = fh.read(size) if magic == MAGIC else b""
                if magic != MAGIC or n < 1 or len(body) != size or size < 1 or \
                        zlib.crc32(body) != crc:
                    break
                if offset > self.n:
                    break  # a gap: nothing after it can be used
                if offset + n > self.n:
                    a, b = decode(body)
                    if a.shape[0] != n or b.shape[0] != n:
                        break
                    skip = self.n - offset
                    self.add(a[skip:], b[skip:])
                    replayed += n - skip
                good = fh.tell()
        if good != os.path.getsize(path):
            os.truncate(path, good)
        return replayed

    # -- checkpoint --------------------------------------------------------------------------
    def checkpoint(self, folder: Path) -> None:
        """Write both halves and the frame sums to ``folder/moments.npz`` atomically, then
        empty the journal (a crash in between leaves records the restart skips)."""
        arrays = {}
        if self.binary:  # the exact integers, not M
            sa_, sb_ = self.frame_sums()
            halves = self.half_counts()
            header = {"format": FORMAT, "n": self.n, "noise_block": self.noise_block,
                      "n_even": halves[0][3], "n_odd": halves[1][3], "binary": True}
            for name, (c, csa, csb, _n) in zip(("even", "odd"), halves, strict=True):
                arrays.update({f"{name}_c": c, f"{name}_sa": csa, f"{name}_sb": csb})
            snap = Snapshot(self.n, (None, None), (None, None), sa_, sb_)
        else:
            snap = self.snapshot()
            header = {"format": FORMAT, "n": snap.n, "noise_block": self.noise_block,
                      "n_even": snap.even[1].n, "n_odd": snap.odd[1].n}
            for name, (m, s) in (("even", snap.even), ("odd", snap.odd)):
                arrays.update({f"{name}_m": m, f"{name}_mean_a": s.mean_a,
                               f"{name}_mean_b": s.mean_b})
        with atomic_path(folder / CHECKPOINT, overwrite=True) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, header=np.array(json.dumps(header)), frame_sums_a=snap.frame_sums_a,
                         frame_sums_b=snap.frame_sums_b, **arrays)
        del snap, arrays
        self.unjournal(folder, 0)

    @classmethod
    def restore(cls, folder: Path, la: DetectorLayout, lb: DetectorLayout, dtype,
                noise_block: int, decode: Decode, path: str = "auto") -> Moments:
        """The moments of ``folder/moments.npz`` (empty when there is none) and the journal's
        blocks after it (``decode(body) -> (frames_a, frames_b)``)."""
        out = cls._checkpointed(folder, la, lb, dtype, noise_block, path)
        out.replay(folder, decode)
        return out

    @classmethod
    def _checkpointed(cls, folder: Path, la: DetectorLayout, lb: DetectorLayout, dtype,
                      noise_block: int, path: str) -> Moments:
        out = cls(la, lb, dtype, noise_block, path)
        file = folder / CHECKPOINT
        if not file.exists():
            return out
        pa, pb = la.n_pix, lb.n_pix
        try:
            with np.load(file, allow_pickle=False) as f:
                header = json.loads(str(f["header"]))
                if header.get("format") != FORMAT or header["noise_block"] != noise_block \
                        or bool(header.get("binary")) != out.binary:
                    raise CPIError(f"{file} is not a {FORMAT} checkpoint of this acquisition")
                halves = []
                for name in ("even", "odd") if out.binary else ():
                    c = np.asarray(f[f"{name}_c"], dtype=np.int64)
                    if c.shape != (pa, pb):
                        raise CPIError(f"{file}: counts of shape {c.shape}, not {(pa, pb)}")
                    halves.append((c, np.asarray(f[f"{name}_sa"], dtype=np.int64),
                                   np.asarray(f[f"{name}_sb"], dtype=np.int64),
                                   int(header[f"n_{name}"])))
                for name in () if out.binary else ("even", "odd"):
                    m = np.ascontiguousarray(f[f"{name}_m"], dtype=np.float32)
                    if m.shape != (pa, pb):
                        raise CPIError(f"{file}: moments of shape {m.shape}, not {(pa, pb)}")
                    s = MomentState(pa, pb)
                    s.n = int(header[f"n_{name}"])
                    s.mean_a[:] = f[f"{name}_mean_a"]
                    s.mean_b[:] = f[f"{name}_mean_b"]
                    halves.append((m, s))
                sums_a = np.asarray(f["frame_sums_a"], dtype=np.float64)
                sums_b = np.asarray(f["frame_sums_b"], dtype=np.float64)
        except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as exc:
            raise CPIError(f"unreadable live checkpoint {file}: {exc}") from exc
        n = int(header["n"])
        n_halves = int(header["n_even"]) + int(header["n_odd"])
        if n_halves != n or sums_a.size != n or sums_b.size != n:
            raise CPIError(f"{file}: inconsistent frame counts")
        out.halves = tuple(_Half(la, lb, out.dtype, path, base=h, binary=out.binary)
                           for h in halves)
        out.n = n
        if n:
            out._sums_a, out._sums_b = [sums_a], [sums_b]
        return out

    def close(self) -> None:
        for h in self.halves:
            h.close()


def finish_gamma(m: np.ndarray, state: MomentState, kappa: int) -> np.ndarray:
    """Gamma ``[P_A, P_B]`` (float32, in place of ``m``) as ``correlate`` finishes it."""
    finalize_inplace(m, state, kappa, "gamma")
    return m


def half_difference(me: np.ndarray, se: MomentState, mo: np.ndarray, so: MomentState,
                    kappa: int, block_rows: int = 256) -> np.ndarray:
    """``Gamma_even - Gamma_odd`` [P_A, P_B] in place of ``me`` (``mo`` is scaled in place):
    ``Gamma_h = M_h / n_h + (1 - kappa) mean_a,h mean_b,h^T`` (what ``finalize_inplace`` gives
    for ``quantity="gamma"``), in float32: it only feeds the noise estimate."""
    me *= np.float32(1.0 / se.n)
    mo *= np.float32(1.0 / so.n)
    me -= mo
    if kappa == 0:
        for r0 in range(0, me.shape[0], block_rows):
            r1 = min(r0 + block_rows, me.shape[0])
            me[r0:r1] += (np.multiply.outer(se.mean_a[r0:r1], se.mean_b)
                          - np.multiply.outer(so.mean_a[r0:r1], so.mean_b)).astype(np.float32)
    return me


def result_of(snap: Snapshot, la: DetectorLayout, lb: DetectorLayout, *, kappa: int,
              offset_a, offset_b, meta: dict):
    """The :class:`~cpi_cl.correlation.CorrelationResult` of all frames of ``snap``."""
    m, s = snap.merged()
    p = PartialMoments(0, snap.n, s, m, snap.frame_sums_a, snap.frame_sums_b, meta)
    return finalize_partial(p, la, lb, kappa=kappa, offset_a=offset_a, offset_b=offset_b)


def remove_checkpoint(folder: Path) -> None:
    """Remove the checkpoint and the journal (the acquisition became a dataset)."""
    for name in (CHECKPOINT, JOURNAL):
        try:
            os.unlink(folder / name)
        except FileNotFoundError:
            pass
