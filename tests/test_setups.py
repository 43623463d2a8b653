"""Named setups against independent references.

* ``--setup authors-clm`` gives the samples of the authors' CLM analysis code: a Gamma computed
  their way (float32 raw moments of mean-binned frames, ``[ya, xa, yb, xb]``) is refocused by
  ``cpi-cl refocus`` and by a small float64 implementation of their sampling written here from
  the paper's steps 1-8 and their conventions (nearest neighbour, grids from the lower edge of
  each range, no correction, D_B mirrored along y, ``t = -r_b / M_B`` on both axes).
* ``--setup single-lens`` refocuses a single-lens acquisition whose frames come from a
  geometric-optics model of the paper's Fig. 1 written here (thin lens, inverted images,
  chaotic light): each object sharpest at its plane, upright, where it is.
* ``cpi-cl check-setup`` finds the orientation of both simulated instruments.

No mocks: the real ``cpi-cl`` entry point, the OpenCL engine on the suite's device, files on
disk.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from cpi_cl.cli.main import main
from cpi_cl.files.dataset import Dataset, save_dataset_npz
from cpi_cl.volumes.stack import load_stack_npz

# --- the authors' CLM: f = 30 mm, M_A = 4.2, M_B = 0.32, 6.5 um pixels binned x2 (in um) ---------
F_UM, MA, MB = 30000.0, 4.2, 0.32
PIXEL_UM, BIN = 6.5, 2
SENSOR_A, SENSOR_B = (32, 28), (24, 20)  # (rows, columns) before binning


def _bin_mean(frames: np.ndarray, k: int) -> np.ndarray:
    """Block means of ``k x k`` pixels of ``[n, h, w]`` frames (their binning), float32."""
    n, h, w = frames.shape
    return frames.reshape(n, h // k, k, w // k, k).mean(axis=(2, 4), dtype=np.float32)


def _authors_gamma(frames_a: np.ndarray, frames_b: np.ndarray) -> np.ndarray:
    """``<I_A I_B> - <I_A><I_B>`` from float32 raw moments, ``[ya, xa, yb, xb]``."""
    a = _bin_mean(frames_a, BIN)
    b = _bin_mean(frames_b, BIN)
    n = a.shape[0]
    a2, b2 = a.reshape(n, -1), b.reshape(n, -1)
    ab = (a2.T @ b2) / np.float32(n)
    g = ab - np.outer(a2.mean(axis=0, dtype=np.float32), b2.mean(axis=0, dtype=np.float32))
    return g.astype(np.float32).reshape(*a.shape[1:], *b.shape[1:])


def _centres(n: int, pitch: float) -> np.ndarray:
    return (np.arange(n) - (n - 1) / 2) * pitch


def _gaussian_frames(rng: np.random.Generator, gamma_2d: np.ndarray,
                     n: int) -> tuple[np.ndarray, np.ndarray]:
    """Chaotic-light intensity frames with cross-covariance ``gamma_2d`` ``[P_A, P_B]``:
    ``I = mean + L xi + noise`` with ``L_A L_B^T = gamma_2d`` and one speckle vector ``xi`` per
    frame."""
    u, s, vt = np.linalg.svd(gamma_2d, full_matrices=False)
    xi = rng.standard_normal((n, s.size))
    a = 100.0 + (xi * np.sqrt(s)) @ u.T + rng.normal(0, 0.5, (n, u.shape[0]))
    b = 100.0 + (xi * np.sqrt(s)) @ vt + rng.normal(0, 0.5, (n, vt.shape[1]))
    return a, b


def _clm_acquisition(rng: np.random.Generator, z_obj: float,
                     n_frames: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """Frames of the authors' CLM looking at an L-shaped target at ``z_obj`` (um): the geometric
    correlation ``O(alpha r_a + beta r_b')`` with D_B's arm mirrored along y (``r_b' = (x_b,
    -y_b)``), point-sampled at the sensor pixels."""
    alpha = -(z_obj / F_UM) / MA
    beta = (1 - z_obj / F_UM) / MB
    ya = _centres(SENSOR_A[0], PIXEL_UM)[:, None, None, None]
    xa = _centres(SENSOR_A[1], PIXEL_UM)[None, :, None, None]
    yb = _centres(SENSOR_B[0], PIXEL_UM)[None, None, :, None]
    xb = _centres(SENSOR_B[1], PIXEL_UM)[None, None, None, :]
    x = alpha * xa + beta * xb
    y = alpha * ya - beta * yb
    target = ((np.abs(x + 4) < 6) & (np.abs(y) < 14)) | ((np.abs(y + 10) < 4) & (np.abs(x) < 12))
    g = target.astype(np.float64) * 40.0
    a, b = _gaussian_frames(rng, g.reshape(math.prod(SENSOR_A), -1), n_frames)
    return a.reshape(n_frames, *SENSOR_A), b.reshape(n_frames, *SENSOR_B)


def _nearest(coord: np.ndarray, n: int, pitch: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest pixel of centres ``(k - (n - 1) / 2) * pitch``; False beyond the outer centres."""
    u = coord / pitch + (n - 1) / 2
    inside = (u >= -1e-9) & (u <= n - 1 + 1e-9)
    return np.clip(np.floor(u + 0.5), 0, n - 1).astype(np.int64), inside


def _authors_axis(alpha: float, beta: float, d: float, na: int, nb: int, pa: float, pb: float):
    """One axis of their sampling (second row ``(0, d)``): the x grid from -FOV/2 in steps of
    dx (eqs. 4, 22, M the closest integer to FOV/dx), the t grid from -T/2 in steps of dt (eqs.
    14, 20), and the detector pixels at ``(x_a, x_b) = B^-1 (x, t)`` (``x_b = t / d``,
    ``x_a = (x - beta x_b) / alpha``)."""
    fov = abs(alpha) * na * pa + abs(beta) * nb * pb
    dx = math.hypot(alpha * pa, beta * pb)
    x = -fov / 2 + np.arange(math.floor(fov / dx + 0.5)) * dx
    t_span = abs(d) * nb * pb
    dt = abs(alpha * d) / math.hypot(beta / pa, alpha / pb)
    t = -t_span / 2 + np.arange(math.floor(t_span / dt + 0.5)) * dt
    x_b = np.broadcast_to(t / d, (x.size, t.size))
    x_a = (x[:, None] - beta * x_b) / alpha
    ia, ok_a = _nearest(x_a, na, pa)
    ib, ok_b = _nearest(x_b, nb, pb)
    return x, ia, ib, ok_a & ok_b


def _authors_plane(gamma: np.ndarray, pitch: float, z: float) -> tuple[np.ndarray, ...]:
    """Their refocused plane at ``z`` (um): ``image[y, x]``, and its x and y coordinates."""
    nya, nxa, nyb, nxb = gamma.shape
    alpha = -(z / F_UM) / MA
    beta = (1 - z / F_UM) / MB
    d = -1 / MB
    x, ixa, ixb, okx = _authors_axis(alpha, beta, d, nxa, nxb, pitch, pitch)
    y, iya, iyb, oky = _authors_axis(alpha, -beta, d, nya, nyb, pitch, pitch)
    g = gamma.astype(np.float64)
    image = np.zeros((y.size, x.size))
    for j in range(y.size):  # sum over t_y, t_x of gamma[ya, xa, yb, xb] at the samples
        s = g[iya[j][:, None, None], ixa[None], iyb[j][:, None, None], ixb[None]]
        image[j] = (s * (oky[j][:, None, None] & okx[None])).sum(axis=(0, 2))
    return image, x, y


def test_authors_clm_preset_gives_the_authors_planes(rng, tmp_path):
    frames_a, frames_b = _clm_acquisition(rng, z_obj=29200.0)
    gamma = _authors_gamma(frames_a, frames_b)
    pitch = PIXEL_UM * BIN
    path = save_dataset_npz(tmp_path / "clm.npz", Dataset.create(gamma, pitch, pitch, unit="um"))
    flags = ["--f", "30000", "--ma", "4.2", "--mb", "0.32", "--z-range", "28000", "30000", "100",
             "--grid-origin", "edge", "--interpolation", "nearest", "--no-correction", "--quiet"]

    def refocus(name: str, *setup: str):
        out = tmp_path / f"{name}.npz"
        assert main(["refocus", str(path), "-o", str(out), *setup, *flags]) == 0
        return load_stack_npz(out)

    stack = refocus("preset", "--setup", "authors-clm")
    mirrored_y_only = refocus("old", "--optics", "clm", "--flip-b", "y")  # the first preset
    assert len(stack) == 21 and stack.meta["optics_setup"] == "authors-clm"
    worst, worst_old = 0.0, 0.0
    for plane, old in zip(stack.planes, mirrored_y_only.planes, strict=True):
        ref, x, y = _authors_plane(gamma, pitch, plane.z)
        np.testing.assert_allclose(plane.x, x, rtol=0, atol=1e-9 * pitch)
        np.testing.assert_allclose(plane.y, y, rtol=0, atol=1e-9 * pitch)
        peak = float(np.abs(ref).max())
        worst = max(worst, float(np.abs(plane.image - ref).max()) / peak)
        worst_old = max(worst_old, float(np.abs(old.image - ref).max()) / peak)
    print(f"authors-clm: worst |difference| / peak {worst:.2e}; the y-only mirror {worst_old:.2e}")
    assert worst <= 1e-5
    assert worst_old > 1e-3  # the reference tells the two apart


# --- the paper's Fig. 1: one lens (f = 100 mm), D_A conjugate to 210 mm, D_B to 190 mm ---------
F, ZA, ZB, LENS_RADIUS = 100.0, 210.0, 190.0, 15.0
N_PIX, PITCH = 24, 0.09  # both detectors: 24 x 24 pixels of 90 um
OFFSET_A, OFFSET_B = (0.3, -0.2), (0.0, 0.25)  # (y, x) of each detector's centre, mm
Z1, Z2 = 193.0, 204.0


def _letter_l(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An L (mm): a stem at x = -0.6 from y = -0.1 up to 0.6, a foot to x = -0.1 along y = 0."""
    stem = (np.abs(x + 0.6) <= 0.1) & (y >= -0.1) & (y <= 0.6)
    foot = (x >= -0.7) & (x <= -0.1) & (np.abs(y) <= 0.1)
    return (stem | foot).astype(np.float64)


def _letter_f(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """An F (mm): a stem at x = 0.2 from y = -0.9 to -0.1, arms to the right at its top and
    middle."""
    stem = (np.abs(x - 0.2) <= 0.1) & (y >= -0.9) & (y <= -0.1)
    top = (x >= 0.1) & (x <= 0.8) & (np.abs(y + 0.2) <= 0.1)
    mid = (x >= 0.1) & (x <= 0.6) & (np.abs(y + 0.55) <= 0.08)
    return (stem | top | mid).astype(np.float64)


SCENE = ((Z1, _letter_l), (Z2, _letter_f))


def _single_lens_gamma(supersample: int = 2) -> np.ndarray:
    """Geometric-optics correlation of the single-lens layout, ``[ya, xa, yb, xb]``.

    Thin lens at z = 0, objects at distance z in front of it. A detector conjugate to the plane
    at ``z_i`` sits at the image distance ``s_i = 1 / (1/f - 1/z_i)``; its point ``u`` (lab
    frame, no mirror) sees the point ``rho = -(z_i / s_i) u`` of that plane (the chief ray
    through the lens centre: a real, inverted image). Chaotic light correlates a pixel pair
    along the straight line through ``rho_a`` (at ``z_a``) and ``rho_b`` (at ``z_b``): the pair's
    value is the sum of the objects' transmissions where that line crosses their planes, if it
    passes the lens (``|line at z = 0| <= radius``). Pixel values are means over
    ``supersample`` points per axis."""
    s_a, s_b = 1 / (1 / F - 1 / ZA), 1 / (1 / F - 1 / ZB)
    sub = (np.arange(supersample) + 0.5) / supersample - 0.5
    c = (np.arange(N_PIX) - (N_PIX - 1) / 2) * PITCH
    gamma = np.zeros((N_PIX,) * 4)
    for dya in sub:
        for dxa in sub:
            for dyb in sub:
                for dxb in sub:
                    ua_y = (OFFSET_A[0] + c + dya * PITCH)[:, None, None, None]
                    ua_x = (OFFSET_A[1] + c + dxa * PITCH)[None, :, None, None]
                    ub_y = (OFFSET_B[0] + c + dyb * PITCH)[None, None, :, None]
                    ub_x = (OFFSET_B[1] + c + dxb * PITCH)[None, None, None, :]
                    ra_x, ra_y = -(ZA / s_a) * ua_x, -(ZA / s_a) * ua_y
                    rb_x, rb_y = -(ZB / s_b) * ub_x, -(ZB / s_b) * ub_y

                    def at(z, ra_x=ra_x, ra_y=ra_y, rb_x=rb_x, rb_y=rb_y):
                        w = (z - ZB) / (ZA - ZB)  # the line's point at z
                        return w * ra_x + (1 - w) * rb_x, w * ra_y + (1 - w) * rb_y

                    lx, ly = at(0.0)
                    lens = (lx * lx + ly * ly) <= LENS_RADIUS**2
                    g = sum(obj(*at(z)) for z, obj in SCENE)
                    gamma += g * lens
    return gamma / supersample**4


def _write_frames(rng: np.random.Generator, tmp_path, gamma: np.ndarray, n_frames: int = 3000):
    a, b = _gaussian_frames(rng, 25.0 * gamma.reshape(N_PIX**2, -1), n_frames)
    pa, pb = tmp_path / "cam_a.npy", tmp_path / "cam_b.npy"
    np.save(pa, a.reshape(n_frames, N_PIX, N_PIX).astype(np.float32))
    np.save(pb, b.reshape(n_frames, N_PIX, N_PIX).astype(np.float32))
    return pa, pb


@pytest.fixture(scope="module")
def single_lens_dataset(tmp_path_factory):
    """A correlated single-lens acquisition (``cpi-cl correlate`` of the simulated frames)."""
    tmp = tmp_path_factory.mktemp("single-lens")
    rng = np.random.default_rng(20240624)
    fa, fb = _write_frames(rng, tmp, _single_lens_gamma())
    out = tmp / "gamma.npz"
    assert main(["correlate", str(fa), str(fb), "-o", str(out), "--pitch-a", str(PITCH),
                 "--pitch-b", str(PITCH), "--offset-a", ",".join(map(str, OFFSET_A)),
                 "--offset-b", ",".join(map(str, OFFSET_B)), "--unit", "mm", "--quiet"]) == 0
    return out


def _ncc(a: np.ndarray, b: np.ndarray) -> float:
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def _mask_on(plane, obj) -> np.ndarray:
    x, y = np.meshgrid(plane.x, plane.y)
    return obj(x, y)


def _refocus_scene(dataset, tmp_path, name: str, *optics: str):
    out = tmp_path / f"{name}.npz"
    assert main(["refocus", str(dataset), "-o", str(out), *optics, "--f", "100", "--za", "210",
                 "--zb", "190", "--z-range", "188", "209", "1", "--aperture",
                 str(LENS_RADIUS), "--quiet"]) == 0
    return load_stack_npz(out)


def test_single_lens_setup_refocuses_each_object_upright_at_its_plane(single_lens_dataset,
                                                                       tmp_path):
    stack = _refocus_scene(single_lens_dataset, tmp_path, "single", "--setup", "single-lens")
    upright = _refocus_scene(single_lens_dataset, tmp_path, "upright", "--optics",
                             "arbitrary-planes")
    zs = [p.z for p in stack.planes]
    for z_obj, obj in SCENE:
        ncc = [_ncc(p.image, _mask_on(p, obj)) for p in stack.planes]
        assert zs[int(np.argmax(ncc))] == z_obj, (z_obj, ncc)  # sharpest at its plane
        plane = stack.planes[zs.index(z_obj)]
        mask = _mask_on(plane, obj)
        mirrored = {"x": mask[:, ::-1], "y": mask[::-1, :], "xy": mask[::-1, ::-1]}
        true_ncc = _ncc(plane.image, mask)
        others = {k: _ncc(plane.image, m) for k, m in mirrored.items()}
        print(f"z = {z_obj}: NCC with the mask {true_ncc:.3f}, with its mirrors {others}")
        assert true_ncc >= 0.8 and all(true_ncc > v + 0.3 for v in others.values())
        # the upright model finds the plane but mirrors it on both axes (its grid is this
        # one negated: alpha and beta change sign), which the single-lens model makes right
        # with no flips
        wrong = upright.planes[zs.index(z_obj)]
        np.testing.assert_allclose(wrong.x, -plane.x[::-1], atol=1e-12)
        upright_ncc = _ncc(wrong.image, _mask_on(wrong, obj))
        print(f"  upright model: NCC with the mask {upright_ncc:.3f}, turned back "
              f"{_ncc(wrong.image[::-1, ::-1], mask):.3f}")
        assert upright_ncc < 0.3 and _ncc(wrong.image[::-1, ::-1], mask) >= 0.8


# --- cpi-cl check-setup -----------------------------------------------------------------------
def _check_setup(capsys, dataset, *flags: str) -> dict:
    assert main(["check-setup", str(dataset), *flags, "--json"]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    with capsys.disabled():  # the ranking, on the terminal with -s
        print(" ".join(flags), "->", [(c["flip_a"], c["flip_b"], round(c["sharpness"], 3))
                                      for c in report["choices"]])
    return report


def test_check_setup_finds_the_single_lens_orientation(single_lens_dataset, capsys):
    lens = ["--f", "100", "--za", "210", "--zb", "190", "--aperture", str(LENS_RADIUS)]
    report = _check_setup(capsys, single_lens_dataset, "--setup", "single-lens", *lens,
                          "--z", str(Z1))
    assert [(c["flip_a"], c["flip_b"]) for c in report["choices"]][0] == ("none", "none")
    assert len(report["choices"]) == 4 and report["decided"]
    assert report["flags"] == "--setup single-lens" and report["margin"] > 0.2
    # the upright model with D_A's inversion written as a flip: D_B needs the same flips
    report = _check_setup(capsys, single_lens_dataset, "--optics", "arbitrary-planes",
                          "--flip-a", "xy", *lens, "--z", f"{Z1},{Z2}")
    assert (report["best"]["flip_a"], report["best"]["flip_b"]) == ("xy", "xy")
    assert report["flags"] == "--flip-a xy --flip-b xy" and report["decided"]
    assert report["z"] == [Z1, Z2] and report["unit"] == "mm"


def _clm_scene(flip_b: tuple[str, ...]) -> Dataset:
    """A CLM dataset (mm) of an L at z = 29.2 mm whose D_B arm is mirrored along ``flip_b``,
    made by :mod:`cpi_cl.scenes.simulate` (the geometric model of eq. 3)."""
    from cpi_cl.model.optics import CorrelationLightFieldMicroscope, Orientation
    from cpi_cl.scenes.simulate import layers_for_model, simulate

    def target(x, y):
        stem = (np.abs(x + 0.008) <= 0.003) & (np.abs(y) <= 0.015)
        foot = (np.abs(y + 0.012) <= 0.003) & (x >= -0.011) & (x <= 0.012)
        return (stem | foot).astype(np.float64)

    model = CorrelationLightFieldMicroscope(30.0, 4.2, 0.32)
    return simulate(layers_for_model(model, [(29.2, target)]), (16, 16), (12, 12), 0.013, 0.013,
                    orientation=Orientation(flip_b=flip_b), unit="mm")


@pytest.mark.parametrize("flip_b", [("y",), ("x",)], ids=["mirrored-y", "mirrored-x"])
def test_check_setup_finds_a_mirrored_clm_arm(flip_b, tmp_path, capsys):
    path = save_dataset_npz(tmp_path / "clm.npz", _clm_scene(flip_b))
    clm = ["--optics", "clm", "--f", "30", "--ma", "4.2", "--mb", "0.32", "--z", "29.2"]
    report = _check_setup(capsys, path, *clm)
    assert report["best"]["flip_b"] == "".join(flip_b) and report["decided"]
    assert report["flags"] == f"--flip-b {''.join(flip_b)}"
    # from the authors' preset (D_B mirrored along y) the flags undo or keep its flip
    report = _check_setup(capsys, path, "--setup", "authors-clm", *clm[2:])
    want = "--setup authors-clm" + ("" if flip_b == ("y",) else " --flip-b x")
    assert report["flags"] == want and report["best"]["given"] == (flip_b == ("y",))
    # the table names the best choice and its flags
    assert main(["check-setup", str(path), *clm]) == 0
    out = capsys.readouterr().out
    assert f"best: flip-a none, flip-b {''.join(flip_b)}: --flip-b {''.join(flip_b)}" in out
    assert "mirrors the image" in out


# --- the models and the request behind the setups ---------------------------------------------
def test_single_lens_magnifications_are_the_thin_lens_ones():
    from cpi_cl.model.optics import ArbitraryPlanes, Orientation, SingleLens, plan_from_model

    lens = SingleLens(F, ZA, ZB)
    for z_i, m in zip((ZA, ZB), lens.magnifications(), strict=True):
        s_i = 1 / (1 / F - 1 / z_i)  # image distance
        assert m == pytest.approx(-s_i / z_i, rel=1e-14) and m < 0  # real, inverted
    assert SingleLens(F, 60.0, ZB).magnifications()[0] > 0  # inside f: virtual, upright
    # the same plan as the upright model with both detectors mirrored on both axes, 4D and 2D
    for four_d in (True, False):
        zs = [185.7, 195.0, 210.0]
        a = plan_from_model(lens, zs, aperture_radius=50.0, four_d=four_d)
        b = plan_from_model(ArbitraryPlanes(F, ZA, ZB), zs, aperture_radius=50.0,
                            four_d=four_d, orientation=Orientation(("x", "y"), ("x", "y")))
        for pa, pb in zip(a.planes, b.planes, strict=True):
            for ca, cb in ((pa.x, pb.x), (pa.y, pb.y)) if four_d else ((pa.x, pb.x),):
                assert (ca.alpha, ca.beta, ca.c, ca.d) == pytest.approx(
                    (cb.alpha, cb.beta, cb.c, cb.d), rel=1e-14)
        assert (a.aperture.p1_x, a.aperture.p2_x) == pytest.approx(
            (b.aperture.p1_x, b.aperture.p2_x), rel=1e-14)


def test_a_setup_in_json_and_manifest_inputs():
    from cpi_cl.request.requests import InputError, RefocusRequest

    clm = {"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32}
    r = RefocusRequest.from_json({"dataset": "d", "optics": clm, "z": [29.0],
                                  "setup": "authors-clm"})
    s = r.to_plan().planes[0]
    assert (s.x.d, s.y.d) == (-1 / 0.32, -1 / 0.32) and s.y.beta == -s.x.beta
    assert RefocusRequest.from_json(r.to_json()) == r and r.to_json()["setup"] == "authors-clm"
    assert r.parameters()["setup"] == "authors-clm"
    undone = RefocusRequest.from_json({**r.to_json(), "flip_b": "none"})
    assert undone.to_json()["flip_b"] == "none"
    assert undone.to_plan().planes[0].y.beta == s.x.beta  # the setup's mirror removed
    with pytest.raises(InputError, match="setup authors-clm needs optics model 'clm'"):
        RefocusRequest.from_json({"dataset": "d", "optics": {
            "model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0},
            "z": [195.0], "setup": "authors-clm"})
    with pytest.raises(InputError, match="setup"):
        RefocusRequest.from_json({"dataset": "d", "optics": clm, "z": [29.0], "setup": "x"})
    # a live acquisition's body is the same inputs: its previews are planned with the setup
    from cpi_cl.server.live.inputs import LiveRequest, plan_of

    live = plan_of(LiveRequest(shape_a=[16, 16], shape_b=[12, 12], optics=clm, z=[29.0],
                               setup="authors-clm"))
    assert live.planes == r.to_plan().planes and live.meta["setup"] == "authors-clm"
    # without a setup the canonical parameters have no setup key: batch sidecars written before
    # setups existed still match
    plain = RefocusRequest.from_json({"dataset": "d", "optics": clm, "z": [29.0]})
    assert "setup" not in plain.parameters() and plain.flip_b == ()


def test_the_authors_t_keeps_the_aperture_range_on_both_axes():
    from cpi_cl.model.planes import plan_layouts
    from cpi_cl.request.requests import RefocusRequest

    ds = Dataset.create(np.ones((6, 7, 5, 4), np.float32), 13.0, 13.0)
    r = RefocusRequest.from_json({"dataset": "d", "optics": {"model": "clm", "f": 30000.0,
                                  "ma": 4.2, "mb": 0.32}, "z": [28500.0], "aperture": 40.0,
                                  "setup": "authors-clm"})
    (lay,) = plan_layouts(ds, r.to_plan(ds))
    # t = -(p1 r_a + p2 r_b) on x, +(p1 r_a + p2 r_b) with the mirror on y: either way the
    # lens's [-radius, radius], not the detectors' rectangle (eq. 14: 3.125 * 4 * 13 = 162.5 on x)
    for g in (lay.gx, lay.gy):
        assert g.t_span == 80.0 and g.t[0] == pytest.approx(-(g.n_t - 1) / 2 * g.dt)
