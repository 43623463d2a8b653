"""``cpi-cl demo --live``: a simulated live acquisition on an embedded service. Chaotic-light
frames of the demo's two-object scene (slits at z = 193 mm, discs at 199 mm) are pushed block by
block; the page ``/static/live.html#live=ID`` shows the planes sharpen, their noise fall and the
depth map form; at the end the acquisition becomes an ordinary dataset."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from cpi_cl.cli.service_demo import embedded_server
from cpi_cl.extras import require
from cpi_cl.files.dataset import Dataset, save_dataset_npz
from cpi_cl.scenes.demo import APERTURE_RADIUS, MODEL, SCENE_Z, demo_dataset
from cpi_cl.scenes.simulate import chaotic_frames


def live_geometry(size: int, block: int) -> dict:
    """The ``POST /live`` body of the demo: two ``size``² detectors of 0.2 mm pixels, the demo's
    optics and planes, a preview after every block."""
    return {"shape_a": [size, size], "shape_b": [size, size], "dtype": "float32",
            "pitch_a": 0.2, "pitch_b": 0.2, "unit": "mm",
            "optics": {"model": "arbitrary-planes", "f": MODEL.f, "za": MODEL.za, "zb": MODEL.zb},
            "z": [189.0 + k for k in range(15)], "aperture": APERTURE_RADIUS, "flip_b": "y",
            "preview_every": block, "noise_block": max(1, block // 8)}


def run_live_demo(out: str | Path = "cpi-cl-demo", size: int = 16, blocks: int = 8,
                  block: int = 128, *, hold: float = 0.0, seed: int | None = None,
                  say=print, port: int | None = None, pace: float = 0.0) -> dict:
    """Run the simulated acquisition; ``say`` gets one line per refreshed preview. ``hold``:
    seconds the server stays up after the acquisition (to look at the page); ``pace``: seconds
    between blocks, so that someone who opens the page sees the volume form block by block
    (the page's address is said before the first block); ``port``: the server's loopback port
    (a free one by default). The acquired Gamma is saved as ``out/live-dataset.npz``. Returns a
    summary."""
    require("service")
    from cpi_cl.clients.live_client import LiveSession

    rng = np.random.default_rng(seed)
    ds = demo_dataset(size)
    g = ds.gamma.reshape(size * size, size * size).astype(np.float64)
    g /= np.abs(g).max()
    previews = []
    with tempfile.TemporaryDirectory(prefix="cpi-cl-live-") as data_dir, \
            embedded_server(Path(data_dir), port=port) as url:
        t0 = time.perf_counter()
        with LiveSession(url, "", live_geometry(size, block)) as s:
            say(f"open {url}/static/live.html#live={s.id} to watch the volume form"
                + (f" (a block every {pace:g} s)" if pace > 0 else ""))
            for k in range(blocks):
                if k and pace > 0:
                    time.sleep(pace)
                a, b = chaotic_frames(rng, g, block)
                s.push(a.reshape(block, size, size), b.reshape(block, size, size))
                doc = s.wait_preview((k + 1) * block, timeout=300)
                snr = [p.get("snr") for p in doc["planes"]]
                best = max(range(len(snr)), key=lambda i: snr[i] or 0.0)
                previews.append({"frames": doc["frames"], "snr": snr})
                say(f"{doc['frames']} frames: preview of {len(snr)} planes, best SNR "
                    f"{snr[best]:.2f} at z = {doc['planes'][best]['z']:g} mm")
            gamma = s.gamma()  # before finishing: then it is a dataset of the service
            finished = s.finish(refocus=False)
        seconds = time.perf_counter() - t0
        if hold > 0:
            say(f"the server stays up for {hold:g} s: {url}/static/live.html#live={s.id}")
            time.sleep(hold)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    saved = save_dataset_npz(folder / "live-dataset.npz",
                             Dataset.create(gamma.reshape(ds.gamma.shape), 0.2, 0.2, unit="mm"))
    return {"server": url, "live": s.id, "dataset": finished["dataset"]["id"],
            "saved": str(saved), "frames": blocks * block, "previews": previews,
            "scene_z": list(SCENE_Z), "seconds": round(seconds, 3)}
