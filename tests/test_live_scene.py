"""Chaotic-light frames of the demo's two-object scene pushed block
by block into a live acquisition; each object's image at its own plane gets closer to the
noise-free one (and its reported SNR rises) as frames accumulate, and the finished dataset is
the float64 Gamma of the same frames."""

from __future__ import annotations

import io

import numpy as np
import requests

from cpi_cl.clients.live_client import parse_sse
from cpi_cl.correlation.h5file import read_result
from cpi_cl.refocus import refocus_stack
from cpi_cl.scenes.demo import SCENE_Z, demo_dataset, demo_plan
from cpi_cl.scenes.simulate import chaotic_frames as simulated_frames
from tests.helpers import rel_err
from tests.server_fixtures import MODEL, Server, auth, make_token
from tests.test_live import OCTET

N = 16  #: detector side (pixels)


def chaotic_frames(rng: np.random.Generator, gamma: np.ndarray, n: int):
    """:func:`cpi_cl.scenes.simulate.chaotic_frames` as ``[n, N, N]`` frames of each detector."""
    a, b = simulated_frames(rng, gamma, n)
    return a.reshape(n, N, N), b.reshape(n, N, N)


def agreement(img: np.ndarray, truth: np.ndarray) -> float:
    """Pearson correlation of a plane with the noise-free plane (1 = the same picture)."""
    x, y = img.ravel() - img.mean(), truth.ravel() - truth.mean()
    return float(x @ y / np.sqrt((x @ x) * (y @ y)))


def test_two_object_scene_sharpens_as_frames_arrive(tmp_path, rng):
    ds = demo_dataset(N)
    g = ds.gamma.reshape(N * N, N * N).astype(np.float64)
    g /= np.abs(g).max()
    truth = refocus_stack(ds, demo_plan(np.array(SCENE_Z)), "reference")
    block, blocks = 128, 8
    a, b = chaotic_frames(rng, g, block * blocks)
    data = tmp_path / "data"
    tok = make_token(data, "scene")
    h = auth(tok)
    geom = {"shape_a": [N, N], "shape_b": [N, N], "dtype": "float32", "pitch_a": 0.2,
            "pitch_b": 0.2, "unit": "mm", "optics": MODEL, "z": list(SCENE_Z),
            "aperture": 50.0, "flip_b": "y", "preview_every": block, "noise_block": 16}
    seen: dict[int, dict] = {}
    with Server(data, workers=0) as srv:
        lid = requests.post(srv.url + "/live", json=geom, headers=h, timeout=60).json()["id"]
        with requests.get(f"{srv.url}/live/{lid}/events", headers=h, stream=True,
                          timeout=(10, 120)) as stream:
            events = parse_sse(stream.iter_lines(decode_unicode=True))
            for k in range(blocks):
                k0, k1 = k * block, (k + 1) * block
                r = requests.post(f"{srv.url}/live/{lid}/frames", timeout=60,
                                  data=a[k0:k1].astype("<f4").tobytes()
                                  + b[k0:k1].astype("<f4").tobytes(),
                                  headers={**h, **OCTET, "Live-Frame-Offset": str(k0)})
                assert r.status_code == 200, r.text
                for kind, doc in events:  # the preview of this block, from the live stream
                    if kind == "preview" and doc["frames"] == k1:
                        break
                images = [np.load(io.BytesIO(requests.get(p["npy"], headers=h,
                                                          timeout=60).content))
                          for p in doc["planes"]]
                seen[k1] = {"doc": doc, "agree": [agreement(img, t.image) for img, t in
                                                  zip(images, truth.planes, strict=True)]}
        out = requests.post(f"{srv.url}/live/{lid}/finish", headers=h, timeout=300).json()
        saved = read_result(data / "datasets" / out["dataset"]["id"] / "data.h5")
    first, last = seen[block], seen[block * blocks]
    for i, z in enumerate(SCENE_Z):
        trend = [round(seen[n]["agree"][i], 3) for n in sorted(seen)]
        snr = [round(seen[n]["doc"]["planes"][i]["snr"], 2) for n in sorted(seen)]
        print(f"z = {z}: agreement {trend}, SNR {snr}")
        assert last["agree"][i] > first["agree"][i] + 0.1, trend
        assert last["agree"][i] > 0.6, trend
        # 8x the frames; the estimate's SNR rose 1.29x to 2x over random draws: 1.15x is the
        # bound that no draw has come near (a flat SNR would fail it)
        assert last["doc"]["planes"][i]["snr"] > 1.15 * first["doc"]["planes"][i]["snr"], snr
    n = a.shape[0]
    fa, fb = a.reshape(n, -1).astype(np.float64), b.reshape(n, -1).astype(np.float64)
    ref = fa.T @ fb / n - np.outer(fa.mean(0), fb.mean(0))
    assert saved.n_frames == n
    assert rel_err(saved.gamma.reshape(ref.shape), ref) <= 1e-6
