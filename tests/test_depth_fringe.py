"""Depth from focus gives no depth where nothing is in focus (the yellow/purple rims
around the demo's discs in depth.png).

A synthetic stack with a known answer: a textured disc at z0, blurred in the other planes by a
gaussian whose width grows with |z - z0| (a thin lens's defocus), on an empty background. Before
the fix every background pixel that the blurred disc reached got the z of the plane where the
blur's edge passed it (the rims); now the disc (and the pixels its in-focus edge reaches
through the focus window) read z0 and everything else is NaN.

The fringe along depth edges: two textured objects at different planes that touch. The focus
window of a pixel next to the edge straddles both, and the pixel took the depth of the one with
more contrast in the window; now the windows that contain it disagree and it has no depth.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from cpi_cl.errors import CPIError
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


# --- the fringe along depth edges ------------------------------------------------------------
Z_LEFT, Z_RIGHT = 4.0, 10.0  # mm: the two objects' planes
EDGE = N // 2  # columns < EDGE belong to the left object, the others to the right one
FINE_Z = np.arange(0.0, 14.0 + 1e-9, 0.25)  # mm, 57 planes


def two_depth_cube(right_texture: float = 1.0, right_mean: float = 0.6, noise: float = 0.0,
                   rng: np.random.Generator | None = None, z: np.ndarray = Z
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``(cube[z, y, x], truth[y, x])``: two textured objects side by side that touch along
    the column ``EDGE``, the left one in focus at ``Z_LEFT`` and the right one at ``Z_RIGHT``,
    each blurred in the other planes ``z`` (mm) by the thin-lens defocus of its own plane (the
    layers are incoherent: their images add). ``truth`` is each pixel's plane by construction.
    ``right_texture`` scales the right object's texture amplitude, ``right_mean`` is its mean
    intensity (the left one's is 0.6)."""
    yy, xx = np.mgrid[:N, :N]
    left = (xx < EDGE) * (0.6 + 0.4 * np.cos(np.pi * xx / 2) * np.cos(np.pi * yy / 2))
    right = (xx >= EDGE) * (right_mean + 0.4 * right_texture * np.cos(np.pi * xx / 3)
                            * np.cos(np.pi * yy / 3))

    def blurred(obj: np.ndarray, zk: float, z_obj: float) -> np.ndarray:
        return gaussian_filter(obj, 0.4 + 0.9 * abs(zk - z_obj), mode="nearest")

    cube = np.stack([blurred(left, zk, Z_LEFT) + blurred(right, zk, Z_RIGHT) for zk in z])
    if noise:
        cube = cube + noise * rng.standard_normal(cube.shape)
    return cube.astype(np.float32), np.where(xx < EDGE, Z_LEFT, Z_RIGHT)


def volume_z(cube: np.ndarray, z: np.ndarray) -> Volume:
    c = -(N - 1) / 2 * DX
    return Volume(cube, (float(z[0]), c, c), (float(z[1] - z[0]), DX, DX), z.copy(), "mm", {})


def edge_distance() -> np.ndarray:
    """Pixels from each pixel to the depth edge (0 on the two columns along it)."""
    xx = np.mgrid[:N, :N][1]
    return np.where(xx >= EDGE, xx - EDGE, EDGE - 1 - xx)


def inner(window: int) -> np.ndarray:
    """Pixels a window away from the scene's own borders (which are not its depth edge)."""
    out = np.zeros((N, N), dtype=bool)
    out[window:-window, window:-window] = True
    return out


@pytest.mark.parametrize(("scene", "window"), [
    (dict(), 5), (dict(), 9), (dict(right_texture=0.5), 5), (dict(right_texture=0.5), 9),
    (dict(right_mean=0.3), 5), (dict(right_mean=1.0, right_texture=0.5), 9),
    (dict(noise=0.03), 5), (dict(right_texture=0.5, noise=0.03), 9),
    (dict(z=FINE_Z), 5), (dict(z=FINE_Z, right_texture=0.5, noise=0.03), 9),
], ids=["equal-5", "equal-9", "weaker-5", "weaker-9", "darker-5", "brighter-weaker-9",
        "noise-5", "weaker-noise-9", "fine-z-5", "fine-z-weaker-noise-9"])
def test_no_fringe_of_the_other_depth_along_a_depth_edge(scene, window, rng):
    """Two objects at 4 and 10 mm touching along a column. The focus window of a pixel next to
    the edge straddles both objects, and its argmax was the plane of the one with more
    contrast in it: a band of up to ``window // 2`` columns along the edge read the other
    object's depth (measured before the fix: 2 columns at window 5, up to 4 at window 9). Now
    no pixel reads a depth more than 1 mm from its own, and every pixel farther from the edge
    than the windows that reach it (``2 * (window // 2)``) keeps the depth it had without the
    edge test; with 0.25 mm planes too (the rule's scale is the focus peak, not a plane)."""
    z = scene.get("z", Z)
    cube, truth = two_depth_cube(rng=rng, **scene)
    dm = depth_map(volume_z(cube, z), window)
    dist = edge_distance()
    wrong = inner(window) & (np.abs(dm.depth - truth) > 1.0)
    assert not wrong.any(), (
        f"{wrong.sum()} pixels read the other object's depth, {sorted(set(dist[wrong]))} px "
        "from the edge")
    finite = np.isfinite(dm.depth)
    assert (dm.index[~finite] == -1).all()
    far = dist > 2 * (window // 2)
    without = depth_map(volume_z(cube, z), window, edge_margin=None)
    np.testing.assert_array_equal(dm.depth[far], without.depth[far])
    left = inner(window) & far & (np.mgrid[:N, :N][1] < EDGE)
    assert finite[left].mean() > 0.95


def test_without_the_edge_test_the_fringe_is_there():
    """The same scene with the depth-edge test switched off (``edge_margin=None``): the band of
    the other object's depth along the edge, within ``window // 2`` of it; what the test above
    removes is this fringe and not something else."""
    cube, truth = two_depth_cube()
    dm = depth_map(volume(cube), WINDOW, edge_margin=None)
    wrong = inner(WINDOW) & (np.abs(dm.depth - truth) > 1.0)
    assert wrong.sum() >= N // 2  # a whole column of it, at least
    assert edge_distance()[wrong].max() <= WINDOW // 2


@pytest.mark.parametrize("texture", [0.1, 0.3])
def test_a_neighbour_without_trusted_texture_is_bounded_to_half_a_window(texture):
    """Bound where nothing decides: the right object's texture (0.1 of the left one's
    amplitude: below the texture test; 0.3: 0.09 of its contrast, below the defocused-neighbour
    test near the left object) gives no window on its side that the map trusts, so none
    disagrees. The pixels whose own window straddles the edge may still read the left object's
    depth, but none farther than ``window // 2`` from the edge; the right object's other
    pixels near the edge have no depth, and where it has one, it is its own."""
    cube, truth = two_depth_cube(right_texture=texture)
    dist = edge_distance()
    right = np.mgrid[:N, :N][1] >= EDGE
    for window in (5, 9):
        dm = depth_map(volume(cube), window)
        wrong = inner(window) & (np.abs(dm.depth - truth) > 1.0)
        assert not wrong.any() or dist[wrong].max() <= window // 2
        mine = inner(window) & right & (dist > window // 2) & np.isfinite(dm.depth)
        assert np.all(np.abs(dm.depth[mine] - Z_RIGHT) <= 1.0)


def test_the_edge_margin_is_checked():
    cube, _ = disc_cube()
    for bad in (-1, 0.5, "1", True):
        with pytest.raises(CPIError, match="edge margin"):
            depth_map(volume(cube), WINDOW, edge_margin=bad)
