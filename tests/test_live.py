"""Live acquisitions against a real ``cpi-cl serve`` on 127.0.0.1: blocks of frames
pushed as raw bytes, Gamma equal to the float64 definition and to ``correlate``, previews read
from the real Server-Sent Events stream, the finished dataset, a killed server resuming from its
checkpoint, hostile requests answered with problem+json 4xx."""

from __future__ import annotations

import io
import json
import threading
import time

import numpy as np
import pytest
import requests

from cpi_cl.clients.live_client import LiveSession, parse_sse
from cpi_cl.correlation import correlate_arrays
from cpi_cl.correlation.h5file import read_result
from cpi_cl.files.dataset import Dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.request.requests import build_plan
from tests.helpers import rel_err, wait_until
from tests.server_fixtures import MODEL, Server, auth, make_token, service_session

SHAPE_A, SHAPE_B = [8, 8], [6, 8]
OCTET = {"Content-Type": "application/octet-stream"}


def geometry(**extra) -> dict:
    g = {"shape_a": SHAPE_A, "shape_b": SHAPE_B, "dtype": "uint16", "pitch_a": 0.2,
         "pitch_b": 0.2, "unit": "mm", "optics": MODEL, "z": [195.0, 200.0, 205.0],
         "aperture": 50.0, "flip_b": "y", "preview_every": 32, "noise_block": 8}
    g.update(extra)
    return g


def frames(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Correlated uint16 frames: a shared fluctuation plus independent noise."""
    common = rng.integers(0, 400, (n, 1, 1))
    a = (common + rng.integers(0, 600, (n, *SHAPE_A))).astype(np.uint16)
    b = (common + rng.integers(0, 600, (n, *SHAPE_B))).astype(np.uint16)
    return a, b


def reference_gamma(a: np.ndarray, b: np.ndarray, kappa: int = 1) -> np.ndarray:
    """``<I_A I_B> - kappa <I_A><I_B>`` in float64, [ya, xa, yb, xb]."""
    n = a.shape[0]
    fa = a.reshape(n, -1).astype(np.float64)
    fb = b.reshape(n, -1).astype(np.float64)
    g = fa.T @ fb / n - kappa * np.outer(fa.mean(0), fb.mean(0))
    return g.reshape(*a.shape[1:], *b.shape[1:])


def body(a: np.ndarray, b: np.ndarray) -> bytes:
    return a.astype("<u2").tobytes() + b.astype("<u2").tobytes()


def is_problem(r: requests.Response, status: int, kind: str | None = None) -> dict:
    assert r.status_code == status, (r.status_code, r.text[:400])
    assert r.headers["content-type"].startswith("application/problem+json"), r.headers
    doc = r.json()
    assert doc["status"] == status
    if kind is not None:
        assert doc["type"].endswith("/" + kind), doc
    return doc


class SSEReader(threading.Thread):
    """Reads ``GET /live/{id}/events`` with requests streaming (bounded read timeout) until a
    preview of ``want`` frames arrives or the deadline passes."""

    def __init__(self, url: str, headers: dict, want: int, deadline: float = 180.0) -> None:
        super().__init__(daemon=True)
        self.url, self.headers, self.want, self.deadline = url, headers, want, deadline
        self.events: list[tuple[str, dict]] = []
        self.connected = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        end = time.monotonic() + self.deadline
        try:
            with requests.get(self.url, headers=self.headers, stream=True,
                              timeout=(10, 30)) as r:
                assert r.status_code == 200, r.text
                assert r.headers["content-type"].startswith("text/event-stream")
                self.connected.set()
                for kind, data in parse_sse(r.iter_lines(decode_unicode=True)):
                    self.events.append((kind, data))
                    if kind == "preview" and data["frames"] >= self.want:
                        return
                    if time.monotonic() > end:
                        return
        except BaseException as exc:  # noqa: BLE001 - reported by the test
            self.error = exc
            self.connected.set()


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """One server for the module (no workers: jobs are only accepted), two users."""
    with service_session(tmp_path_factory, "live", "alice", workers=0, others=("bob",)) as s:
        yield s["srv"], s["tokens"]


def test_live_push_events_gamma_preview_finish(service, rng):
    srv, tokens = service
    h = auth(tokens["alice"])
    r = requests.post(srv.url + "/live", json=geometry(), headers=h, timeout=60)
    assert r.status_code == 201, r.text
    acq = r.json()
    lid = acq["id"]
    assert r.headers["location"].endswith(f"/live/{lid}")
    assert acq["frame_bytes_a"] == 2 * 64 and acq["frame_bytes_b"] == 2 * 48
    assert acq["gamma_shape"] == [*SHAPE_A, *SHAPE_B] and acq["state"] == "receiving"

    sizes = [13, 20, 7, 24, 16]  # blocks straddle the 8-frame noise blocks and 32-frame previews
    total = sum(sizes)
    a, b = frames(rng, total)
    reader = SSEReader(f"{srv.url}/live/{lid}/events", h, total)
    reader.start()
    assert reader.connected.wait(60) and reader.error is None, reader.error
    k = 0
    for n in sizes:
        r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[k:k + n], b[k:k + n]),
                          headers={**h, **OCTET, "Live-Frame-Offset": str(k)}, timeout=60)
        assert r.status_code == 200, r.text
        assert r.json() == {"frames": k + n, "accepted": n, "duplicate": False}
        if k == 13:  # a retried block is acknowledged again, not counted twice
            r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[:13], b[:13]),
                              headers={**h, **OCTET, "Live-Frame-Offset": "0"}, timeout=60)
            assert r.json() == {"frames": k + n, "accepted": 0, "duplicate": True}
        k += n
    reader.join(180)
    assert not reader.is_alive() and reader.error is None, reader.error
    kinds = [e[0] for e in reader.events]
    assert kinds[0] == "state" and "preview" in kinds
    preview = [d for kind, d in reader.events if kind == "preview"][-1]
    assert preview["frames"] == total
    assert preview["operator_builds"] == 1  # one prepared operator for every preview
    assert [p["z"] for p in preview["planes"]] == [195.0, 200.0, 205.0]
    for p in preview["planes"]:
        assert p["noise"] is not None and p["noise"] > 0 and p["signal"] > 0

    # Gamma of the pushed frames: the float64 definition and `correlate` of the same frames
    g = np.load(io.BytesIO(requests.get(f"{srv.url}/live/{lid}/gamma.npy", headers=h,
                                        timeout=60).content))
    ref = reference_gamma(a, b)
    err = rel_err(g, ref)
    print(f"live Gamma vs float64 definition: {err:.2e}")
    assert g.dtype == np.float32 and g.shape == ref.shape and err <= 1e-6
    res = correlate_arrays(a, b, hash_inputs=False)
    assert rel_err(g, res.gamma) <= 1e-6

    # the preview planes are that Gamma refocused at the planes
    ds = Dataset.create(ref, 0.2, 0.2, unit="mm")
    plan = build_plan({"dataset": "x", "optics": MODEL, "z": [195.0, 200.0, 205.0],
                       "aperture": 50.0, "flip_b": "y"}, four_d=True)
    expect = refocus_stack(ds, plan, "reference")
    for kk, p in enumerate(preview["planes"]):
        got = np.load(io.BytesIO(requests.get(p["npy"], headers=h, timeout=60).content))
        assert list(got.shape) == p["shape"]
        assert rel_err(got, expect.planes[kk].image) <= 1e-4, kk
        png = requests.get(p["png"], headers=h, timeout=60)
        assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    depth = requests.get(preview["depth"]["npy"], headers=h, timeout=60)
    assert depth.status_code == 200 and np.load(io.BytesIO(depth.content)).ndim == 2

    # finish: an ordinary dataset (same id) and a refocus job
    r = requests.post(f"{srv.url}/live/{lid}/finish", json={"refocus": True}, headers=h,
                      timeout=300)
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["dataset"]["id"] == lid and out["live"]["state"] == "finished"
    assert out["job"]["status"] in ("accepted", "running", "successful")
    assert out["live"]["job"] == out["job"]["jobID"]
    d = requests.get(f"{srv.url}/datasets/{lid}", headers=h, timeout=60).json()
    assert d["kind"] == "gamma" and d["shape"] == [*SHAPE_A, *SHAPE_B]
    saved = read_result(srv.data_dir / "datasets" / lid / "data.h5")
    assert saved.n_frames == total and saved.unit == "mm"
    assert rel_err(saved.gamma, ref) <= 1e-6
    np.testing.assert_array_equal(saved.frame_sums_a, a.reshape(total, -1).sum(1))
    # finishing again is the same answer; frames are refused now
    r2 = requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=60)
    assert r2.status_code == 200 and r2.json()["dataset"]["id"] == lid
    is_problem(requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[:1], b[:1]),
                             headers={**h, **OCTET}, timeout=60), 409, "live-finished")


def test_live_hostile_requests(service, rng):
    srv, tokens = service
    h, other = auth(tokens["alice"]), auth(tokens["bob"])
    lid = requests.post(srv.url + "/live", json=geometry(max_block_frames=4), headers=h,
                        timeout=60).json()["id"]
    a, b = frames(rng, 5)
    url = f"{srv.url}/live/{lid}/frames"
    pair = 2 * (64 + 48)
    # wrong size: not a whole number of frame pairs, or empty
    doc = is_problem(requests.post(url, data=body(a[:2], b[:2])[:-3], headers={**h, **OCTET},
                                   timeout=60), 400, "invalid-frames-size")
    assert doc["frame_bytes_a"] == 128 and doc["frame_bytes_b"] == 96
    is_problem(requests.post(url, data=b"", headers={**h, **OCTET}, timeout=60), 400,
               "invalid-frames-size")
    # too big for this acquisition's blocks (4 frames), declared or streamed (chunked)
    is_problem(requests.post(url, data=body(a, b), headers={**h, **OCTET}, timeout=60), 413,
               "block-too-large")
    chunks = iter([body(a, b)[:pair * 3], body(a, b)[pair * 3:]])
    is_problem(requests.post(url, data=chunks, headers={**h, **OCTET}, timeout=60), 413,
               "block-too-large")
    # beyond any block: the outer guard refuses the declared length before reading
    huge = requests.post(url, data=iter([b"x" * 10]), timeout=60,
                         headers={**h, **OCTET, "Content-Length": str(1 << 40)})
    is_problem(huge, 413, "body-too-large")
    # wrong media type, malformed and mismatched offsets
    is_problem(requests.post(url, data=body(a[:1], b[:1]), timeout=60,
                             headers={**h, "Content-Type": "text/plain"}), 415)
    is_problem(requests.post(url, data=body(a[:1], b[:1]), timeout=60,
                             headers={**h, **OCTET, "Live-Frame-Offset": "-1"}), 400,
               "invalid-header")
    doc = is_problem(requests.post(url, data=body(a[:1], b[:1]), timeout=60,
                                   headers={**h, **OCTET, "Live-Frame-Offset": "7"}), 409,
                     "frame-offset-mismatch")
    assert doc["frames"] == 0
    # unknown id, another user's id, no token: nothing leaks
    for u in (f"{srv.url}/live/{'0' * 32}/frames", url):
        who = h if "0000" in u else other
        is_problem(requests.post(u, data=body(a[:1], b[:1]), headers={**who, **OCTET},
                                 timeout=60), 404, "no-such-live-acquisition")
    for path in ("", "/events", "/gamma.npy", "/planes/0.png", "/preview"):
        is_problem(requests.get(f"{srv.url}/live/{lid}{path}", headers=other, timeout=60), 404)
    is_problem(requests.post(f"{srv.url}/live/{lid}/finish", headers=other, timeout=60), 404)
    is_problem(requests.post(url, data=body(a[:1], b[:1]), headers=OCTET, timeout=60), 401)
    # nothing was counted by any of these
    assert requests.get(f"{srv.url}/live/{lid}", headers=h, timeout=60).json()["frames"] == 0
    is_problem(requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=60), 409,
               "no-frames")
    # NaN frames of a float acquisition keep nothing
    fid = requests.post(srv.url + "/live", json=geometry(dtype="float32"), headers=h,
                        timeout=60).json()["id"]
    fa, fb = a[:2].astype("<f4"), b[:2].astype("<f4")
    fa[1, 2, 3] = np.nan
    is_problem(requests.post(f"{srv.url}/live/{fid}/frames", data=fa.tobytes() + fb.tobytes(),
                             headers={**h, **OCTET}, timeout=60), 422, "invalid-frames")
    # geometries that give nothing: bad shapes, a plane with no grid, a Gamma too large
    for bad, status in ((geometry(shape_a=[0, 8]), 422), (geometry(dtype="complex64"), 422),
                        (geometry(shape_b=[8]), 400), (geometry(roi_a=[4, 4, 8, 8]), 400),
                        (geometry(z=[]), 422), (geometry(shape_a=[4096, 4096],
                                                         shape_b=[4096, 4096]), 413)):
        is_problem(requests.post(srv.url + "/live", json=bad, headers=h, timeout=60), status)
    is_problem(requests.post(srv.url + "/live", data="{not json", timeout=60,
                             headers={**h, "Content-Type": "application/json"}), 400)
    for x in (lid, fid):
        assert requests.delete(f"{srv.url}/live/{x}", headers=h, timeout=60).status_code == 204


def test_live_expires_keeping_its_frames(service, rng):
    srv, tokens = service
    h = auth(tokens["alice"])
    lid = requests.post(srv.url + "/live", json=geometry(expire_seconds=1.0), headers=h,
                        timeout=60).json()["id"]
    a, b = frames(rng, 10)
    r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a, b), headers={**h, **OCTET},
                      timeout=60)
    assert r.status_code == 200, r.text
    wait_until(lambda: requests.get(f"{srv.url}/live/{lid}", headers=h, timeout=60)
               .json()["state"] == "expired", timeout=60, interval=0.2, what="expiry")
    doc = is_problem(requests.post(f"{srv.url}/live/{lid}/frames", data=body(a, b),
                                   headers={**h, **OCTET}, timeout=60), 410, "live-expired")
    assert doc["frames"] == 10
    out = requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=300).json()
    saved = read_result(srv.data_dir / "datasets" / out["dataset"]["id"] / "data.h5")
    assert saved.n_frames == 10 and rel_err(saved.gamma, reference_gamma(a, b)) <= 1e-6


def test_live_python_client(service, rng):
    srv, tokens = service

    from cpi_cl.clients.client import Client

    a, b = frames(rng, 70)
    with Client(srv.url, tokens["alice"]).live(geometry(kappa=0, preview_every=64)) as s:
        s.push(a[:30], b[:30])
        s.push(a[30:], b[30:])
        assert s.frames == 70
        p = s.wait_preview(64, timeout=180)
        assert p["frames"] >= 64
        assert rel_err(s.gamma(), reference_gamma(a, b, kappa=0)) <= 1e-6
        with pytest.raises(Exception, match="dtype"):
            s.push(a.astype(np.float32), b.astype(np.float32))
    assert s.dataset == s.id and s.info["state"] == "finished"
    again = LiveSession(srv.url, tokens["alice"], live_id=s.id).open()
    assert again.status()["frames"] == 70


@pytest.mark.parametrize("checkpoint_seconds", [0.0, 600.0])
def test_live_restart_resumes_from_checkpoint(tmp_path, rng, checkpoint_seconds):
    """SIGKILL between blocks (the moments checkpointed after every block, or only journalled,
    a torn journal record after them): every acknowledged frame is kept, none is counted
    twice, and the result equals one uninterrupted run."""
    data = tmp_path / "data"
    tok = make_token(data, "carol")
    h = auth(tok)
    a, b = frames(rng, 60)
    blocks = [(0, 25), (25, 40), (40, 60)]
    srv = Server(data, workers=0)
    srv.start()
    try:
        lid = requests.post(srv.url + "/live", json=geometry(checkpoint_seconds=checkpoint_seconds),
                            headers=h, timeout=60).json()["id"]
        for k0, k1 in blocks[:2]:
            r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[k0:k1], b[k0:k1]),
                              headers={**h, **OCTET, "Live-Frame-Offset": str(k0)}, timeout=60)
            assert r.status_code == 200, r.text
        srv.kill()
        folder = data / "live" / lid
        assert (folder / "moments.npz").exists() == (checkpoint_seconds == 0)
        with open(folder / "frames.log", "ab") as fh:  # a crash in the middle of an append
            fh.write(b"CPILIVE1" + bytes(20))
        srv.start()
        st = requests.get(f"{srv.url}/live/{lid}", headers=h, timeout=60).json()
        assert st["frames"] == 40 and st["state"] == "receiving"
        # the client did not see the second answer: it sends that block again
        r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[25:40], b[25:40]),
                          headers={**h, **OCTET, "Live-Frame-Offset": "25"}, timeout=60)
        assert r.json() == {"frames": 40, "accepted": 0, "duplicate": True}
        r = requests.post(f"{srv.url}/live/{lid}/frames", data=body(a[40:], b[40:]),
                          headers={**h, **OCTET, "Live-Frame-Offset": "40"}, timeout=60)
        assert r.json()["frames"] == 60
        srv.stop()  # a clean stop resumes too
        srv.start()
        g = np.load(io.BytesIO(requests.get(f"{srv.url}/live/{lid}/gamma.npy", headers=h,
                                            timeout=60).content))
        assert rel_err(g, reference_gamma(a, b)) <= 1e-6
        one_run = correlate_arrays(a, b, hash_inputs=False).gamma
        assert rel_err(g, one_run) <= 1e-6
        with requests.get(f"{srv.url}/live/{lid}/events", headers=h, stream=True,
                          timeout=(10, 120)) as r:  # the resumed acquisition previews again
            for kind, d in parse_sse(r.iter_lines(decode_unicode=True)):
                if kind == "preview":
                    assert d["frames"] == 60
                    break
        out = requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=300).json()
        saved = read_result(data / "datasets" / out["dataset"]["id"] / "data.h5")
        assert saved.n_frames == 60
        np.testing.assert_array_equal(saved.frame_sums_b, b.reshape(60, -1).sum(1))
        assert not (data / "live" / lid / "moments.npz").exists()
        listed = requests.get(f"{srv.url}/live", headers=h, timeout=60).json()["live"]
        assert [x["id"] for x in listed] == [lid]
        json.dumps(listed)
    finally:
        srv.stop()


def test_live_1d_detectors_with_roi_and_binning(service, rng):
    """``[N, w]`` frames, a D_A ROI and 2-pixel binning: Gamma [xa, xb] of the binned ROIs,
    plane previews as PNG bands, no depth map."""
    srv, tokens = service
    g = geometry(shape_a=[16], shape_b=[12], dtype="uint8", roi_a=[2, 0, 12, 1], binning=2,
                 preview_every=16, z=[195.0, 200.0])
    g.pop("flip_b")
    a = rng.integers(0, 200, (40, 16), dtype=np.uint8)
    b = rng.integers(0, 200, (40, 12), dtype=np.uint8)
    with LiveSession(srv.url, tokens["alice"], g) as s:
        assert s.info["gamma_shape"] == [6, 6]
        s.push(a, b)
        p = s.wait_preview(40, timeout=180)
        assert p["depth"] is None and [x["shape"] for x in p["planes"]][0][0] > 0
        png = requests.get(p["planes"][0]["png"], headers=auth(tokens["alice"]), timeout=60)
        assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
        ba = a[:, 2:14].reshape(40, 6, 2).sum(-1)
        bb = b.reshape(40, 6, 2).sum(-1)
        assert rel_err(s.gamma(), reference_gamma(ba, bb)) <= 1e-6
    assert s.info["state"] == "finished"
