"""Pixel geometry of a detector: region of interest and block binning.

A :class:`Roi` ``(x, y, w, h)`` is in sensor pixels (``x`` the column of the first pixel), then
block binning ``(by, bx)`` by sum or mean; the binned pitch is ``pitch * bin`` (detector length
units). Binned images are ``[x]`` (1D detectors) or ``[y, x]`` with row-major pixel index
``p = y * w + x``. Frame readers are in :mod:`cpi_cl.correlation.sources`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from cpi_cl.errors import FramesError

if TYPE_CHECKING:
    from cpi_cl.correlation.sources import FrameSource

@dataclass(frozen=True)
class Roi:
    """A region of a sensor in pixels: first column ``x``, first row ``y``, width, height."""

    x: int
    y: int
    w: int
    h: int

    @classmethod
    def parse(cls, text: str) -> Roi:
        """``"x,y,w,h"`` (image sensors) or ``"x,w"`` (1D detectors)."""
        try:
            v = [int(s) for s in text.split(",")]
        except ValueError as exc:
            raise FramesError(f"ROI must be integers x,y,w,h (or x,w), got {text!r}") from exc
        if len(v) == 4:
            return cls(*v)
        if len(v) == 2:
            return cls(v[0], 0, v[1], 1)
        raise FramesError(f"ROI must be x,y,w,h (or x,w for 1D detectors), got {text!r}")

    def as_list(self) -> list[int]:
        return [self.x, self.y, self.w, self.h]


@dataclass(frozen=True)
class Binning:
    """Block binning ``by x bx`` by ``"sum"`` or ``"mean"``; ``crop`` drops the trailing rows and
    columns that do not fill a block (otherwise a size not divisible by the bin is an error)."""

    by: int = 1
    bx: int = 1
    mode: str = "sum"
    crop: bool = False

    def __post_init__(self) -> None:
        if self.by < 1 or self.bx < 1:
            raise FramesError(f"bin factors must be >= 1, got {self.by}x{self.bx}")
        if self.mode not in ("sum", "mean"):
            raise FramesError(f"bin mode must be 'sum' or 'mean', got {self.mode!r}")


@dataclass(frozen=True)
class DetectorLayout:
    """Where one detector's pixels come from and how they are binned.

    ``ndim`` 1: frames ``[frame, x]``, binned image ``[x]``; ``ndim`` 2: frames ``[frame, y, x]``,
    binned image ``[y, x]`` (row-major pixel index ``p = y * w + x``). ``raw_pitch`` is the sensor
    pixel pitch ``(y, x)`` in detector length units; :attr:`pitch` the binned one.
    """

    name: str
    ndim: int
    sensor: tuple[int, int]
    roi: Roi
    by: int
    bx: int
    mode: str
    raw_pitch: tuple[float, float]
    packed: bool = False
    requested_roi: Roi | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        if self.ndim == 1:
            return (self.roi.w // self.bx,)
        return (self.roi.h // self.by, self.roi.w // self.bx)

    @property
    def n_pix(self) -> int:
        return int(np.prod(self.shape))

    @property
    def pitch(self) -> tuple[float, float]:
        return (self.raw_pitch[0] * self.by, self.raw_pitch[1] * self.bx)

    @property
    def scale(self) -> float:
        """Factor applied to block sums: 1 (sum) or ``1 / (by * bx)`` (mean)."""
        return 1.0 if self.mode == "sum" else 1.0 / (self.by * self.bx)

    def crop(self, chunk: np.ndarray) -> tuple[np.ndarray, int]:
        """The ROI of a storage chunk ``[n, (h,) w]`` as a 3D view ``[n, h, w']`` and the bit
        offset of its first pixel (bit-packed: ``w'`` are bytes; else 0)."""
        c = chunk if chunk.ndim == 3 else chunk[:, None, :]
        r = self.roi
        rows = slice(r.y, r.y + r.h)
        if not self.packed:
            return c[:, rows, r.x : r.x + r.w], 0
        b0, b1 = r.x // 8, (r.x + r.w - 1) // 8 + 1
        return c[:, rows, b0:b1], r.x % 8

    def pixels(self, chunk: np.ndarray) -> np.ndarray:
        """ROI pixel values ``[n, h, w]`` (bit-packed frames unpacked to uint8 0/1)."""
        view, bit0 = self.crop(chunk)
        if not self.packed:
            return view
        bits = np.unpackbits(view, axis=-1, count=bit0 + self.roi.w)
        return bits[..., bit0:]

    def _blocks(self, px: np.ndarray) -> np.ndarray:
        n = px.shape[0]
        hb, wb = (1, self.shape[0]) if self.ndim == 1 else self.shape
        return px.reshape(n, hb, self.by, wb, self.bx)

    def binned_into(self, px: np.ndarray, shift: np.ndarray, out: np.ndarray) -> None:
        """``out[k, p] = scale * blocksum(px[k])[p] - shift[p]`` in float32 (``out`` [n, P])."""
        n = px.shape[0]
        hb, wb = (1, self.shape[0]) if self.ndim == 1 else self.shape
        o3 = out.reshape(n, hb, wb)
        s3 = shift.reshape(hb, wb)
        if self.by == 1 and self.bx == 1:
            np.subtract(px, s3, out=o3, dtype=np.float32)
            return
        # block sums as by * bx strided adds over a few frames at a time (cache-sized): several
        # times faster than a 5D reshape-sum; float32 sums of integer counts are exact < 2**24
        step = max(1, (1 << 20) // max(1, px[0].nbytes))
        by, bx = self.by, self.bx
        for k0 in range(0, n, step):
            o, f = o3[k0 : k0 + step], px[k0 : k0 + step]
            np.copyto(o, f[:, 0 : hb * by : by, 0 : wb * bx : bx], casting="unsafe")
            for dy in range(by):
                for dx in range(bx):
                    if dy or dx:
                        np.add(o, f[:, dy : hb * by : by, dx : wb * bx : bx], out=o,
                               casting="unsafe")
            if self.mode == "mean":
                o *= np.float32(self.scale)
            o -= s3

    def sums(self, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Float64 ``(pixel sums over the frames [P], frame sums over the pixels [n])`` of the
        binned values (exact for integer frames)."""
        acc = np.float64 if px.dtype.kind == "f" else np.int64
        pix = np.add.reduce(px, axis=0, dtype=acc)
        hb, wb = (1, self.shape[0]) if self.ndim == 1 else self.shape
        pix = pix.reshape(hb, self.by, wb, self.bx).sum(axis=(1, 3)).reshape(-1)
        frames = px.sum(axis=(1, 2), dtype=acc)
        pix, frames = pix.astype(np.float64), frames.astype(np.float64)
        if self.mode == "mean":
            pix *= self.scale
            frames *= self.scale
        return pix, frames

    def describe(self) -> dict:
        return {
            "ndim": self.ndim,
            "sensor": list(self.sensor),
            "roi": self.roi.as_list(),
            "requested_roi": None if self.requested_roi is None else self.requested_roi.as_list(),
            "bin": [self.by, self.bx],
            "bin_mode": self.mode,
            "shape": list(self.shape),
            "raw_pitch": list(self.raw_pitch),
            "pitch": list(self.pitch),
            "bit_packed": self.packed,
        }


def resolve_layout(name: str, source: FrameSource, roi: Roi | None, binning: Binning,
                   raw_pitch: tuple[float, float] = (1.0, 1.0)) -> DetectorLayout:
    """Check ``roi`` against the sensor and ``binning`` against the ROI; returns the layout
    (with the ROI cropped to whole blocks when ``binning.crop``)."""
    fshape = source.frame_shape
    ndim = len(fshape)
    h, w = (1, fshape[0]) if ndim == 1 else fshape
    if ndim == 1 and binning.by != 1:
        raise FramesError(f"D_{name.upper()}: 1D frames can only be binned along x")
    if any(not math.isfinite(p) or p <= 0 for p in raw_pitch):
        raise FramesError(f"D_{name.upper()}: pitch must be positive, got {raw_pitch}")
    r = roi if roi is not None else Roi(0, 0, w, h)
    if ndim == 1 and (r.y != 0 or r.h != 1):
        raise FramesError(f"D_{name.upper()}: a 1D detector's ROI is x,w; got {r.as_list()}")
    if r.w < 1 or r.h < 1:
        raise FramesError(f"D_{name.upper()}: ROI {r.as_list()} is empty")
    if r.x < 0 or r.y < 0 or r.x + r.w > w or r.y + r.h > h:
        raise FramesError(
            f"D_{name.upper()}: ROI x={r.x}, y={r.y}, w={r.w}, h={r.h} lies outside the "
            f"{w}x{h} (w x h) sensor of {source.name}"
        )
    eff = r
    rem_y, rem_x = r.h % binning.by, r.w % binning.bx
    if rem_y or rem_x:
        if not binning.crop:
            raise FramesError(
                f"D_{name.upper()}: ROI {r.w}x{r.h} (w x h) is not divisible by the bin "
                f"{binning.bx}x{binning.by}; choose another bin or allow cropping (--crop)"
            )
        eff = replace(r, w=r.w - rem_x, h=r.h - rem_y)
        if eff.w < 1 or eff.h < 1:
            raise FramesError(f"D_{name.upper()}: ROI {r.as_list()} is smaller than one bin")
    return DetectorLayout(name, ndim, (h, w), eff, binning.by, binning.bx, binning.mode,
                          (float(raw_pitch[0]), float(raw_pitch[1])),
                          packed=source.packed_width is not None,
                          requested_roi=r if eff != r else None)
