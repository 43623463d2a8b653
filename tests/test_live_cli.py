"""``cpi-cl live --follow FOLDER`` against a real server: each complete NAME_A/NAME_B pair is
pushed once, in natural order; an incomplete pair holds back the ones after it; a restart (the
state file) pushes nothing twice, also when it stopped in the middle of a pair."""

from __future__ import annotations

import json

import numpy as np
import requests
import tifffile

from tests.helpers import rel_err
from tests.server_fixtures import Server, auth, cli, make_token
from tests.test_live import frames, geometry, reference_gamma


def test_live_follow_folder_pushes_each_pair_once(tmp_path, rng):
    data = tmp_path / "data"
    tok = make_token(data, "lab")
    h = auth(tok)
    folder = tmp_path / "frames"
    folder.mkdir()
    geom = tmp_path / "geometry.json"
    geom.write_text(json.dumps(geometry(max_block_frames=8)))
    a, b = frames(rng, 50)
    parts = {"run2": (0, 12), "run10": (12, 30), "run11": (30, 41), "run12": (41, 50)}

    def write(name: str, tiff: bool = False) -> None:
        k0, k1 = parts[name]
        if tiff:
            tifffile.imwrite(folder / f"{name}_A.tif", a[k0:k1])
            tifffile.imwrite(folder / f"{name}_B.tif", b[k0:k1])
        else:
            np.save(folder / f"{name}_A.npy", a[k0:k1])
            np.save(folder / f"{name}_B.npy", b[k0:k1])

    with Server(data, workers=0) as srv:
        def follow(*extra: str):
            r = cli("live", "--follow", str(folder), "--server", srv.url, "--token", tok,
                    "--once", "--poll", "0.2", *extra, timeout=180)
            assert r.returncode == 0, r.stderr
            return r

        write("run10")
        write("run2", tiff=True)
        np.save(folder / "run11_A.npy", a[30:41])  # run11_B is not written yet
        # an .npy that is still being written (its header promises more bytes) is not complete
        np.save(folder / "run12_A.npy", a[41:50])
        np.save(folder / "run12_B.npy", b[41:50])
        full = (folder / "run12_B.npy").read_bytes()
        (folder / "run12_B.npy").write_bytes(full[: len(full) - 10])
        r = follow("--geometry", str(geom))
        state = json.loads((folder / ".cpi-cl-live.json").read_text())
        lid = state["live"]
        assert list(state["done"]) == ["run2", "run10"]  # natural order: run2 before run10
        assert state["done"]["run10"]["offset"] == 12 and state["frames"] == 30
        assert "pushed run2" in r.stdout and "run11" not in r.stdout
        assert f"/static/live.html#live={lid}" in r.stdout

        # a run with nothing new pushes nothing; then run11 and run12 complete
        follow()
        assert requests.get(f"{srv.url}/live/{lid}", headers=h, timeout=60).json()["frames"] == 30
        np.save(folder / "run11_B.npy", b[30:41])
        (folder / "run12_B.npy").write_bytes(full)
        # stop "in the middle of run12": its frames reached the server, the state file says
        # it was being pushed (as if the command died before writing it as done)
        follow()
        state = json.loads((folder / ".cpi-cl-live.json").read_text())
        assert state["frames"] == 50
        done = state["done"].pop("run12")
        state["pending"] = {"name": "run12", "offset": done["offset"]}
        state["frames"] = done["offset"]
        (folder / ".cpi-cl-live.json").write_text(json.dumps(state))
        r = follow("--finish")
        assert "pushed run12" in r.stdout and f"dataset {lid}" in r.stdout
        st = requests.get(f"{srv.url}/live/{lid}", headers=h, timeout=60).json()
        assert st["frames"] == 50 and st["state"] == "finished"  # run12 counted once
        from cpi_cl.correlation.h5file import read_result

        saved = read_result(data / "datasets" / lid / "data.h5")
        assert saved.n_frames == 50 and rel_err(saved.gamma, reference_gamma(a, b)) <= 1e-6

        # the folder belongs to that acquisition on that server
        r = cli("live", "--follow", str(folder), "--server", "http://127.0.0.1:9", "--once",
                timeout=60)
        assert r.returncode == 2 and "follows acquisition" in r.stderr
        other = tmp_path / "empty"
        other.mkdir()
        r = cli("live", "--follow", str(other), "--server", srv.url, "--token", tok, "--once",
                timeout=60)
        assert r.returncode == 2 and "--geometry" in r.stderr
