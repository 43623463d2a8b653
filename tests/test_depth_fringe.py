"""Depth from focus gives no depth where nothing is in focus (the yellow/purple rims
around the demo's discs in depth.png).

A synthetic stack with a known answer: a textured disc at z0, blurred in the other planes by a
gaussian whose width grows with |z - z0| (a thin lens's defocus), on an empty background. Before
the fix every background pixel that the blurred disc reached got the z of the plane where the
blur's edge passed it (the rims); now the disc (and the pixels its in-focus edge reaches
through the focus window) read z0 and everything else is NaN.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from cpi_cl.volumes.depth import depth_map
from cpi_cl.volumes.grid import Volume
from cpi_cl.volumes.previews import write_previews
from cpi_cl.volumes.stack import Plane, Stack

N = 64  # pixels per side
DX = 0.1  # mm per pixel
Z = np.arange(0.0, 15.0)  # mm, 15 planes
Z0 = 7.0  # mm, the disc's plane
RADIUS = 8  # pixels
WINDOW = 5


def disc_cube(noise: float = 0.0, rng: np.random.Generator | None = None,
              z0: float = Z0) -> tuple[np.ndarray, np.ndarray]:
    """``(cube[z, y, x], r[y, x])``: the defocused disc stack and the distance (pixels) of
    each pixel from the disc's centre."""
    yy, xx = np.mgrid[:N, :N]
    r = np.hypot(yy - N / 2 + 0.5, xx - N / 2 + 0.5)
    texture = 0.6 + 0.4 * np.cos(np.pi * xx / 2) * np.cos(np.pi * yy / 2)  # 4-pixel period
    disc = (r <= RADIUS) * texture
    cube = np.stack([gaussian_filter(disc, 0.4 + 0.9 * abs(z - z0), mode="constant")
                     for z in Z])
    if noise:
        cube = cube + noise * rng.standard_normal(cube.shape)
    return cube.astype(np.float32), r


def volume(cube: np.ndarray) -> Volume:
    c = -(N - 1) / 2 * DX
    return Volume(cube, (float(Z[0]), c, c), (1.0, DX, DX), Z.copy(), "mm", {})


def test_the_disc_reads_z0_and_its_defocus_halo_reads_nothing():
    cube, r = disc_cube()
    dm = depth_map(volume(cube), WINDOW)
    on = r <= RADIUS - 1
    assert np.isfinite(dm.depth[on]).mean() > 0.95
    assert np.nanmax(np.abs(dm.depth[on] - Z0)) <= 0.5
    # every pixel that got a depth got the disc's: no rim of other z around it
    finite = np.isfinite(dm.depth)
    wrong = finite & (np.abs(dm.depth - Z0) > 1.0)
    assert not wrong.any(), (
        f"{wrong.sum()} pixels with a spurious depth, at r = "
        f"{np.unique(np.round(r[wrong])).tolist()} px, z = {np.unique(dm.depth[wrong]).tolist()}")
    # only the disc and the reach of the focus window around its edge are measured
    assert not finite[r > RADIUS + WINDOW].any()
    assert (dm.index[~finite] == -1).all()


def test_noise_alone_gives_no_depth(rng):
    """Where the scene is empty the focus curve is noise with no peak: NaN, not a random z."""
    cube, r = disc_cube(noise=0.05, rng=rng)
    dm = depth_map(volume(cube), WINDOW)
    far = r > RADIUS + 3 * WINDOW
    assert np.isfinite(dm.depth[far]).mean() < 0.01
    on = r <= RADIUS - 1
    assert np.isfinite(dm.depth[on]).mean() > 0.9
    assert abs(np.nanmedian(dm.depth[on]) - Z0) <= 0.5


def test_a_focus_at_the_end_of_the_stack_is_not_a_depth():
    """Best focus on the last plane: the object may be at or beyond it, its z is unknown (and
    its blur in the planes before it is no depth either)."""
    cube, r = disc_cube(z0=float(Z[-1]))
    dm = depth_map(volume(cube), WINDOW)
    assert not np.isfinite(dm.depth).any()


def test_a_two_plane_stack_still_has_a_depth():
    cube, r = disc_cube()
    vol = volume(cube[[6, 7]])
    vol.z, vol.origin = Z[[6, 7]], (6.0, *vol.origin[1:])
    dm = depth_map(vol, WINDOW)
    assert np.nanmedian(dm.depth[r <= RADIUS - 1]) == pytest.approx(Z0)


def test_depth_tif_and_png_mask_the_halo(tmp_path):
    """The files the previews write: NaN in depth.tif, the NaN grey in depth.png."""
    import tifffile
    from PIL import Image

    from cpi_cl.volumes.render import NAN_RGB

    cube, r = disc_cube()
    x = (np.arange(N) - (N - 1) / 2) * DX
    planes = [Plane(float(z), 1.0, 0.0, cube[k], x.copy(), x.copy()) for k, z in enumerate(Z)]
    write_previews(Stack(planes, {"unit": "mm"}), tmp_path)
    depth = tifffile.imread(tmp_path / "depth.tif")
    assert depth.shape == (N, N)
    ring = (r > RADIUS + WINDOW) & (r < RADIUS + 4 * WINDOW)
    assert np.isnan(depth[ring]).all()
    assert np.nanmax(np.abs(depth - Z0)) <= 0.5
    png = np.asarray(Image.open(tmp_path / "depth.png").convert("RGB"))
    zoom = 256 // N
    sample = png[: N * zoom: zoom, : N * zoom: zoom][ring]
    # the label and the scale bar are drawn over the image; the rest of the ring is NaN grey
    grey = np.all(sample == NAN_RGB, axis=-1)
    assert grey.mean() > 0.9


def test_no_depth_where_a_plane_does_not_see_the_pixel():
    """The planes' fields of view change with z; a pixel outside some of them has an incomplete
    focus curve, whose argmax is no best focus (before: the z of a plane whose edge passed it)."""
    cube, r = disc_cube()
    c = (N - 1) / 2 * DX
    x = -c + DX * np.arange(N)
    extents = [(-c, c, -c, c) if k >= 3 else (0.0, c, -c, c) for k in range(Z.size)]
    cube[:3, :, x < 0] = 0.0  # the common grid is 0 outside a plane's field of view
    dm = depth_map(volume(cube), WINDOW, extents=extents)
    left = np.broadcast_to(x < 0, r.shape)
    assert not np.isfinite(dm.depth[left]).any()
    right = (r <= RADIUS - 1) & np.broadcast_to(x > (WINDOW // 2 + 0.5) * DX, r.shape)
    assert right.sum() > 20 and np.isfinite(dm.depth[right]).mean() > 0.95
