"""Live acquisitions of bit-packed 1-bit frames and of one sensor with two ROIs,
against a real ``cpi-cl serve`` on 127.0.0.1: packed rows (MSB first, rows padded to whole
bytes, as ``cpi-cl correlate --bit-packed`` reads them) are counted exactly by popcount, so the
live Gamma is the float64 definition rounded once -- across blocks, checkpoints and a killed
server -- and equal to ``BinaryCorrelator`` (``cpi-cl correlate``'s path) on the same frames;
a one-sensor acquisition takes each frame once; ``cpi-cl live --follow`` pushes such files."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import requests

from cpi_cl.clients.live_client import LiveSession
from cpi_cl.correlation import ArraySource, Binning, Roi, resolve_layout
from cpi_cl.correlation.binary import BinaryCorrelator
from cpi_cl.errors import CPIError
from tests.helpers import rel_err
from tests.server_fixtures import MODEL, Server, auth, cli, make_token
from tests.test_live import reference_gamma

OCTET = {"Content-Type": "application/octet-stream"}


def geometry(**extra) -> dict:
    g = {"dtype": "bit1", "pitch_a": 0.2, "pitch_b": 0.2, "unit": "mm", "optics": MODEL,
         "z": [195.0, 200.0], "aperture": 50.0, "flip_b": "y", "preview_every": 10**6,
         "noise_block": 8}
    g.update(extra)
    return g


def spad(rng, n: int, shape, p: float = 0.3, common=None) -> np.ndarray:
    """0/1 frames: a pixel fires with probability ``p``, more often on frames where ``common``
    (shared chaotic fluctuation) is high."""
    q = p if common is None else np.clip(p * (0.5 + common), 0, 1)
    q = np.broadcast_to(np.reshape(q, (-1,) + (1,) * len(shape)) if np.ndim(q) else q,
                        (n, *shape))
    return (rng.random((n, *shape)) < q).astype(np.uint8)


def assert_rounded_once(g: np.ndarray, ref: np.ndarray) -> None:
    """Every element within a few float32 ulps of the float64 value (exact counts: only the
    final divisions round), not merely a small overall relative error."""
    tol = 4 * np.finfo(np.float32).eps * np.abs(ref) + 1e-12
    bad = np.abs(g.astype(np.float64) - ref) > tol
    assert not bad.any(), (int(bad.sum()), float(np.abs(g - ref)[bad].max()))


def packed(x: np.ndarray) -> np.ndarray:
    return np.packbits(x.astype(bool), axis=-1)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    root = tmp_path_factory.mktemp("live-bin")
    data = root / "data"
    tok = make_token(data, "alice")
    with Server(data, workers=0) as srv:
        yield srv, tok


def test_bit1_blocks_checkpoint_restart_exact(tmp_path, rng):
    """Packed rows of 12 and 10 pixels (padded bytes), blocks straddling the noise blocks, a
    checkpoint mid-way and a SIGKILL after it: Gamma is the float64 definition rounded once and
    equals BinaryCorrelator's on the same frames; the finished dataset too."""
    data = tmp_path / "data"
    tok = make_token(data, "lab")
    h = auth(tok)
    sa, sb = [8, 12], [6, 10]
    n = 300
    common = rng.random(n)
    a, b = spad(rng, n, sa, 0.3, common), spad(rng, n, sb, 0.25, common)
    with Server(data, workers=0) as srv:
        r = requests.post(srv.url + "/live", json=geometry(shape_a=sa, shape_b=sb,
                                                          checkpoint_seconds=3600), headers=h,
                          timeout=60)
        assert r.status_code == 201, r.text
        info = r.json()
        lid = info["id"]
        assert info["dtype"] == "bit1" and info["storage_shape_a"] == [8, 2]
        assert info["frame_bytes_a"] == 8 * 2 and info["frame_bytes_b"] == 6 * 2
        k = 0
        for i, m in enumerate((37, 64, 1, 98, 100)):
            if i == 3:  # a server killed mid-acquisition: the journal holds blocks 0..2
                srv.kill()
                srv.start()
            body = packed(a[k:k + m]).tobytes() + packed(b[k:k + m]).tobytes()
            r = requests.post(f"{srv.url}/live/{lid}/frames", data=body,
                              headers={**h, **OCTET, "Live-Frame-Offset": str(k)}, timeout=60)
            assert r.status_code == 200, r.text
            assert r.json()["frames"] == k + m
            k += m
            if i == 3:  # a checkpoint of the exact counts (stop checkpoints), then a restart
                srv.restart()
        g = np.load(io.BytesIO(requests.get(f"{srv.url}/live/{lid}/gamma.npy", headers=h,
                                            timeout=60).content))
        ref = reference_gamma(a, b)
        print(f"bit1 live Gamma vs float64: {rel_err(g, ref):.2e}")
        assert g.dtype == np.float32 and g.shape == ref.shape
        assert_rounded_once(g, ref)
        # BinaryCorrelator (cpi-cl correlate's popcount path) on the same packed frames
        lays = [resolve_layout(nm, ArraySource(packed(x[:1]), packed_width=x.shape[-1]),
                               None, Binning()) for nm, x in (("a", a), ("b", b))]
        bc = BinaryCorrelator(*lays)
        bc.update(packed(a), packed(b))
        res = bc.result()
        np.testing.assert_array_equal(g, res.gamma)
        r = requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=300)
        assert r.status_code == 200, r.text
        from cpi_cl.correlation.h5file import read_result

        saved = read_result(srv.data_dir / "datasets" / lid / "data.h5")
        assert saved.n_frames == n
        np.testing.assert_array_equal(saved.gamma, res.gamma)
        np.testing.assert_array_equal(saved.mean_a, res.mean_a)


def test_bit1_refuses_wrong_sizes(service, rng):
    srv, tok = service
    h = auth(tok)
    lid = requests.post(srv.url + "/live", json=geometry(shape_a=[4, 9], shape_b=[4, 9]),
                        headers=h, timeout=60).json()["id"]
    # 9-pixel rows are 2 bytes: a body of unpacked bytes (9 per row) is refused whole
    r = requests.post(f"{srv.url}/live/{lid}/frames", data=bytes(2 * 4 * 9),
                      headers={**h, **OCTET}, timeout=60)
    assert r.status_code == 400 and r.json()["type"].endswith("/invalid-frames-size"), r.text
    s = LiveSession(srv.url, tok, live_id=lid).open()
    with pytest.raises(CPIError, match="0 and 1"):
        s.push(np.full((2, 4, 9), 2, np.uint8), np.zeros((2, 4, 9), np.uint8))
    assert s.push(spad(rng, 3, [4, 9]), spad(rng, 3, [4, 9])) == 3  # packed by the client
    s.close()
    # one sensor: a roi_b outside it, or a shape_b of another rank, is a clear 400
    for extra in ({"shape_a": [4, 16], "roi_a": [0, 0, 8, 4], "roi_b": [12, 0, 8, 4]},
                  {"shape_a": [4, 16], "shape_b": [16]}):
        r = requests.post(srv.url + "/live", json=geometry(**extra), headers=h, timeout=60)
        assert r.status_code == 400 and r.json()["type"].endswith("/invalid-geometry"), r.text


def test_one_sensor_two_rois_pushed_once(service, rng):
    """shape_b null: D_A and D_B are roi_a and roi_b of one [10, 16] uint16 sensor; each frame
    crosses the wire once (frame_bytes_b 0) and Gamma is that of the two crops."""
    srv, tok = service
    h = auth(tok)
    g = geometry(dtype="uint16", shape_a=[10, 16], roi_a=[0, 1, 8, 8], roi_b=[8, 2, 7, 6],
                 preview_every=40)
    with LiveSession(srv.url, tok, g) as s:
        assert s.info["single_sensor"] and s.info["frame_bytes_b"] == 0
        assert s.info["gamma_shape"] == [8, 8, 6, 7]
        common = rng.integers(0, 300, (90, 1, 1))
        frames = (common + rng.integers(0, 500, (90, 10, 16))).astype(np.uint16)
        with pytest.raises(CPIError, match="one sensor"):
            s.push(frames[:2], frames[:2])
        r = requests.post(f"{srv.url}/live/{s.id}/frames",
                          data=frames[:5].astype("<u2").tobytes(), headers={**h, **OCTET},
                          timeout=60)
        assert r.status_code == 200 and r.json()["frames"] == 5, r.text
        s.status()  # the session learns the 5 frames pushed beside it
        assert s.push(frames[5:]) == 90
        got = s.gamma()
        ref = reference_gamma(frames[:, 1:9, 0:8], frames[:, 2:8, 8:15])
        assert rel_err(got, ref) <= 1e-6
        p = s.wait_preview(80, timeout=120)
        assert p["frames"] >= 80
    assert s.dataset == s.id


def test_follow_bit1_one_sensor_files(tmp_path, rng):
    """`cpi-cl live --follow` on a bit1 one-sensor acquisition: NAME.npy files of 0/1 frames
    and of already packed rows, pushed once each, in natural order; the dataset is exact."""
    data = tmp_path / "data"
    tok = make_token(data, "lab")
    folder = tmp_path / "frames"
    folder.mkdir()
    geom = tmp_path / "geometry.json"
    # a 6 x 20 SPAD sensor (3-byte rows), ROIs at odd bit offsets of the packed rows
    geom.write_text(json.dumps(geometry(shape_a=[6, 20], roi_a=[1, 0, 9, 6],
                                        roi_b=[11, 1, 8, 5], max_block_frames=50)))
    n = 200
    common = rng.random(n)
    f = spad(rng, n, [6, 20], 0.3, common)
    np.save(folder / "run2.npy", f[:70].astype(bool))  # 0/1 frames: packed by the client
    np.save(folder / "run10.npy", packed(f[70:200]))  # already packed uint8 rows
    args = ("live", "--follow", str(folder), "--token", tok, "--once", "--poll", "0.2")
    with Server(data, workers=0) as srv:
        r = cli(*args, "--server", srv.url, "--geometry", str(geom), timeout=180)
        assert r.returncode == 0, r.stderr
        state = json.loads((folder / ".cpi-cl-live.json").read_text())
        assert list(state["done"]) == ["run2", "run10"] and state["frames"] == n
        r = cli(*args, "--server", srv.url, "--finish", timeout=180)  # nothing new: none twice
        assert r.returncode == 0, r.stderr
        lid = state["live"]
        from cpi_cl.correlation.h5file import read_result

        saved = read_result(srv.data_dir / "datasets" / lid / "data.h5")
        assert saved.n_frames == n
        ref = reference_gamma(f[:, 0:6, 1:10], f[:, 1:6, 11:19])
        assert_rounded_once(saved.gamma, ref)
        lays = [resolve_layout(nm, ArraySource(packed(f[:1]), packed_width=20), roi, Binning())
                for nm, roi in (("a", Roi(1, 0, 9, 6)), ("b", Roi(11, 1, 8, 5)))]
        bc = BinaryCorrelator(*lays)
        bc.update(packed(f))
        np.testing.assert_array_equal(saved.gamma, bc.result().gamma)
