"""Image rendering for previews: robust contrast stretch, colour map, scale bar, labels.

Images are ``[y, x]`` with row 0 the smallest y, drawn top to bottom (as in Fiji and napari).
Pixel steps are in physical units; scale bars have a 1-2-5 length in the stack's unit.
"""

from __future__ import annotations

import math

import numpy as np

from cpi_cl.model.units import symbol

#: Control points of a perceptually uniform blue-green-yellow map (viridis-like), 0..1.
_CMAP = np.array([
    [0.267, 0.005, 0.329], [0.283, 0.141, 0.458], [0.254, 0.265, 0.530],
    [0.207, 0.372, 0.553], [0.164, 0.471, 0.558], [0.128, 0.567, 0.551],
    [0.135, 0.659, 0.518], [0.267, 0.749, 0.441], [0.478, 0.821, 0.318],
    [0.741, 0.873, 0.150], [0.993, 0.906, 0.144],
])
NAN_RGB = (40, 40, 40)


def stretch(image: np.ndarray, lo_pct: float = 0.5, hi_pct: float = 99.5,
            mask: np.ndarray | None = None,
            limits: tuple[float, float] | None = None) -> np.ndarray:
    """8-bit image: ``limits`` (or the ``lo_pct``/``hi_pct`` percentiles of the finite pixels
    inside ``mask``) map to 0/255, clipped. A flat image maps to mid-grey."""
    img = np.asarray(image, dtype=np.float64)
    lo, hi = limits if limits is not None else robust_limits(img, lo_pct, hi_pct, mask)
    if not hi > lo:
        out = np.full(img.shape, 128, dtype=np.uint8)
        out[~np.isfinite(img)] = 0
        return out
    v = np.clip((img - lo) / (hi - lo), 0.0, 1.0)
    return np.nan_to_num(v * 255.0 + 0.5, nan=0.0).astype(np.uint8)


def robust_limits(img: np.ndarray, lo_pct: float = 0.5, hi_pct: float = 99.5,
                  mask: np.ndarray | None = None) -> tuple[float, float]:
    """Percentile limits of the finite pixels (inside ``mask``); min/max if those coincide."""
    vals = np.asarray(img, dtype=np.float64)
    sel = np.isfinite(vals) if mask is None else (np.isfinite(vals) & mask)
    v = vals[sel]
    if v.size == 0:
        return 0.0, 0.0
    lo, hi = (float(x) for x in np.percentile(v, [lo_pct, hi_pct]))
    if hi <= lo:
        lo, hi = float(v.min()), float(v.max())
    return lo, hi


def colormap(values: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """RGB uint8 ``[..., 3]`` of ``values`` on the map; NaN -> dark grey."""
    v = np.asarray(values, dtype=np.float64)
    t = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.full(v.shape, 0.5)
    pos = np.nan_to_num(t, nan=0.0) * (len(_CMAP) - 1)
    i = np.minimum(pos.astype(int), len(_CMAP) - 2)
    f = (pos - i)[..., None]
    rgb = (_CMAP[i] * (1 - f) + _CMAP[i + 1] * f) * 255 + 0.5
    out = rgb.astype(np.uint8)
    out[~np.isfinite(v)] = NAN_RGB
    return out


def upscale_factor(shape: tuple[int, ...], min_side: int = 256, max_side: int = 1024) -> int:
    """Integer zoom so that the smaller side reaches ``min_side`` without the larger side
    passing ``max_side`` (at least 1)."""
    small, large = min(shape[:2]), max(shape[:2])
    f = max(1, math.ceil(min_side / max(small, 1)))
    return max(1, min(f, max_side // max(large, 1)))


def nice_length(target: float) -> float:
    """The largest 1, 2 or 5 x 10^k not above ``target`` (> 0)."""
    if not target > 0 or not math.isfinite(target):
        return 0.0
    e = 10.0 ** math.floor(math.log10(target))
    return max(m * e for m in (1, 2, 5) if m * e <= target * (1 + 1e-12))


def format_length(value: float, unit: str) -> str:
    """``"5 µm"``: the value with the unit's symbol (``"5 unknown unit"`` when it is not known)."""
    return f"{value:g} {symbol(unit)}"


def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)


def drawable(text: str, font) -> str:
    """``text`` with characters the font has no glyph for spelled in ASCII (Pillow's bundled
    font lacks ``µ``: ``"5 µm"`` would be drawn as ``"5 ▯m"``, so it becomes ``"5 um"``)."""
    import numpy as np

    def mask(ch: str):
        m = font.getmask(ch)
        return m.size, bytes(np.asarray(m, dtype=np.uint8).ravel())

    missing = mask("\uffff")  # a code point no font has: its mask is the "no glyph" box
    for ch, ascii_form in (("µ", "u"), ("μ", "u")):
        if ch in text and mask(ch) == missing:
            text = text.replace(ch, ascii_form)
    return text


def to_pil(pixels: np.ndarray, zoom: int):
    """Greyscale ``[h, w]`` or RGB ``[h, w, 3]`` uint8 as an RGB PIL image zoomed ``zoom``x."""
    from PIL import Image

    arr = np.asarray(pixels, dtype=np.uint8)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if zoom > 1:
        arr = np.repeat(np.repeat(arr, zoom, axis=0), zoom, axis=1)
    return Image.fromarray(np.ascontiguousarray(arr), "RGB")


def draw_scale_bar(img, pixel_size: float, unit: str, zoom: int) -> None:
    """A 1-2-5 scale bar (about a fifth of the width) with its length, bottom left."""
    from PIL import ImageDraw

    if not (pixel_size > 0 and math.isfinite(pixel_size)):
        return
    w, h = img.size
    length = nice_length(0.22 * w / zoom * pixel_size)
    if length <= 0:
        return
    bar = max(1, round(length / pixel_size * zoom))
    size = max(10, min(w, h) // 22)
    d = ImageDraw.Draw(img)
    x0, y1 = max(4, w // 40), h - max(4, h // 40)
    thick = max(3, size // 3)
    d.rectangle([x0 - 1, y1 - thick - 1, x0 + bar + 1, y1 + 1], fill=(0, 0, 0))
    d.rectangle([x0, y1 - thick, x0 + bar, y1], fill=(255, 255, 255))
    label_text(img, format_length(length, unit), (x0, y1 - thick - size - 6), size)


def label_text(img, text: str, xy: tuple[int, int], size: int | None = None) -> None:
    """White text with a black outline at ``xy`` (top left)."""
    from PIL import ImageDraw

    size = size or max(10, min(img.size) // 22)
    d = ImageDraw.Draw(img)
    font = _font(size)
    d.text(xy, drawable(text, font), fill=(255, 255, 255), font=font,
           stroke_width=max(1, size // 8), stroke_fill=(0, 0, 0))


def colorbar(height: int, lo: float, hi: float, unit: str, width: int = 90):
    """A vertical colour bar image (``lo`` at the bottom) with three labelled ticks."""
    from PIL import Image, ImageDraw

    img = Image.new("RGB", (width, height), (0, 0, 0))
    size = max(10, min(16, height // 18))
    top, bottom = 2 * size + 6, max(8, size)
    n = max(2, height - top - bottom)
    vals = np.linspace(hi, lo, n)
    strip = colormap(vals, lo, hi)[:, None, :].repeat(16, axis=1)
    img.paste(Image.fromarray(np.ascontiguousarray(strip), "RGB"), (6, top))
    d = ImageDraw.Draw(img)
    for frac in (0.0, 0.5, 1.0):
        y = top + round(frac * (n - 1))
        v = hi + frac * (lo - hi)
        d.line([(22, y), (28, y)], fill=(255, 255, 255))
        d.text((30, y - size // 2), f"{v:.4g}", fill=(255, 255, 255), font=_font(size))
    d.text((6, 2), drawable(f"z ({symbol(unit)})", _font(size)), fill=(255, 255, 255),
           font=_font(size))
    return img


def side_by_side(left, right):
    """``left`` and ``right`` PIL images side by side (black background)."""
    from PIL import Image

    out = Image.new("RGB", (left.width + right.width, max(left.height, right.height)))
    out.paste(left, (0, 0))
    out.paste(right, (left.width, 0))
    return out
