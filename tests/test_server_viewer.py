"""The viewer's routes of a real ``cpi-cl serve`` (``/jobs/{id}/view...``): one plane, section,
projection frame or value per request, with the other result routes' auth and 4xx problems
for every bad index or coordinate (never a 500). A simulated two-object scene (the demo's
slits at z = 193 mm and discs at 199 mm, refocused on a non-uniform z list) has the section
through each object peak at that object's depth: the depths and positions are the scene's
(cpi_cl.scenes.demo), not numbers the viewer produced."""

from __future__ import annotations

import io

import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client
from cpi_cl.scenes.demo import SCENE_Z
from cpi_cl.volumes.read import read_stack
from tests.server_fixtures import auth, dataset_file, inputs, service_session

#: non-uniform planes (mm), both objects' depths among them, given out of order
Z = [203.0, 189.0, 191.0, 192.0, 193.0, 193.5, 194.0, 196.0, 198.0, 199.0, 200.0]
#: the demo scene (cpi_cl/scenes/demo.py): slits (lines along y) centred at x = -2.6, -1.6,
#: -0.6 mm at z = 193 mm; discs of radius 0.35 mm at (x, y) = (1.6, +-1.0) mm at z = 199 mm
SLIT = (-1.6, 0.0, SCENE_Z[0])
DISC = (1.6, 1.0, SCENE_Z[1])


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with service_session(tmp_path_factory, "viewer", "alice") as s:
        url, tok = s["srv"].url, s["tok"]
        path, _ds = dataset_file(s["base"], 32)
        c = Client(url, tok, url_store=s["base"] / "tus-urls.json")
        dataset = c.upload(path)
        r = requests.post(f"{url}/processes/refocus/execution", headers=auth(tok),
                          json=inputs(dataset, Z), timeout=60)
        assert r.status_code == 201, r.text
        job = r.json()["jobID"]
        c.wait(job, progress=False, timeout=300)
        yield {**s, "url": url, "job": job, "client": c, "dataset": dataset,
               "view": f"{url}/jobs/{job}/view", "h": auth(tok)}


def npy(r: requests.Response) -> np.ndarray:
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/octet-stream"
    return np.load(io.BytesIO(r.content), allow_pickle=False)


def axis_of(r: requests.Response, name: str) -> np.ndarray:
    first, step, n = r.headers[name].split()
    return float(first) + float(step) * np.arange(int(n))


def test_view_document_lists_the_planes_in_ascending_z(env):
    doc = requests.get(env["view"], headers=env["h"], timeout=60).json()
    assert doc["unit"] == "mm" and doc["dims"] == "zyx" and doc["z_known"]
    assert [p["z"] for p in doc["planes"]] == sorted(Z)  # the real, non-uniform z
    assert doc["limits"]["lo"] < doc["limits"]["hi"]
    assert doc["mip_angles"][0] == 0 and len(doc["mip_angles"]) > 4
    assert set(doc["links"]) == {"plane", "section", "projection", "value"}


def test_section_through_each_object_peaks_at_its_depth(env):
    h, view = env["h"], env["view"]
    zs = np.array(sorted(Z))
    for x, y, depth in (SLIT, DISC, (DISC[0], -DISC[1], DISC[2])):
        r = requests.get(f"{view}/section", params={"axis": "xz", "y": y}, headers=h, timeout=60)
        sec, u = npy(r), axis_of(r, "X-Axis-U")
        assert sec.shape == (len(Z), u.size) and r.headers["X-Planes"] == str(len(Z))
        column = sec[:, int(np.argmin(np.abs(u - x)))]
        assert zs[int(np.nanargmax(column))] == depth, (x, y, column)
        r = requests.get(f"{view}/section", params={"axis": "yz", "x": x}, headers=h, timeout=60)
        sec, u = npy(r), axis_of(r, "X-Axis-U")
        column = sec[:, int(np.argmin(np.abs(u - y)))]
        assert zs[int(np.nanargmax(column))] == depth, (x, y, column)


def test_plane_value_and_the_stack_agree(env, tmp_path):
    """The plane route and the value route give the job's own planes (read here from the
    stack.npz download, which is in the order requested)."""
    h, view = env["h"], env["view"]
    got = env["client"].download(env["job"], tmp_path / "stack.npz")
    stack = read_stack(got)
    by_z = {p.z: p for p in stack.planes}
    k = sorted(Z).index(193.5)
    r = requests.get(f"{view}/planes/{k}", headers=h, timeout=60)
    plane = by_z[193.5]
    np.testing.assert_array_equal(npy(r), plane.image)
    np.testing.assert_allclose(axis_of(r, "X-Axis-X"), np.sort(plane.x), atol=1e-9)
    j, i = 7, 11
    v = requests.get(f"{view}/value", params={"plane": k, "x": plane.x[j], "y": plane.y[i]},
                     headers=h, timeout=60).json()
    assert (v["i"], v["j"], v["z"], v["unit"]) == (i, j, 193.5, "mm")
    assert v["value"] == float(plane.image[i, j])
    r = requests.get(f"{view}/planes/{k}", params={"step": 2, "rows": "4:10", "cols": "3:9"},
                     headers=h, timeout=60)
    block = np.asarray(plane.image, np.float64)[4:10, 3:9].reshape(3, 2, 3, 2).mean(axis=(1, 3))
    np.testing.assert_allclose(npy(r), block, rtol=1e-6)


def test_projection_frames_line_up_and_are_pngs(env):
    from PIL import Image

    h, view = env["h"], env["view"]
    sizes = set()
    for angle in (0, 45, 90):
        r = requests.get(f"{view}/projection", params={"angle": angle, "cmap": "magma"},
                         headers=h, timeout=120)
        assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
        img = Image.open(io.BytesIO(r.content))
        assert img.mode == "RGB"
        sizes.add(img.size)
        assert float(r.headers["X-Angle"]) == angle
    assert len(sizes) == 1  # every angle has the same frame: the turn does not jump
    frame = npy(requests.get(f"{view}/projection", params={"angle": 0, "f": "npy"}, headers=h,
                             timeout=120))
    assert np.isfinite(frame).any() and np.isnan(frame).any()  # the volume, and around it


@pytest.mark.parametrize(("path", "params", "status", "kind"), [
    ("/planes/99", {}, 404, "no-such-plane"),
    ("/planes/-1", {}, 404, "no-such-plane"),
    ("/planes/first", {}, 422, "invalid-parameter"),
    ("/planes/0", {"rows": "9:3"}, 400, "coordinate-out-of-range"),
    ("/planes/0", {"cols": "0:100000"}, 400, "coordinate-out-of-range"),
    ("/planes/0", {"rows": "a:b"}, 400, "invalid-parameter"),
    ("/planes/0", {"step": 0}, 422, "invalid-parameter"),
    ("/section", {"axis": "xz"}, 400, "invalid-parameter"),
    ("/section", {"axis": "yz", "x": "nan"}, 400, "invalid-parameter"),
    ("/section", {"axis": "xz", "y": "inf"}, 400, "invalid-parameter"),
    ("/section", {"axis": "xz", "y": 1e9}, 400, "coordinate-out-of-range"),
    ("/section", {"axis": "xy", "y": 0}, 422, "invalid-parameter"),
    ("/section", {"axis": "xz", "y": 0, "width": 100000}, 422, "invalid-parameter"),
    ("/projection", {"angle": "nan"}, 400, "invalid-parameter"),
    ("/projection", {"angle": 1e6}, 400, "invalid-parameter"),
    ("/projection", {"size": 4}, 422, "invalid-parameter"),
    ("/projection", {"cmap": "jet"}, 422, "invalid-parameter"),
    ("/projection", {"lo": "-inf"}, 400, "invalid-parameter"),
    ("/value", {"plane": 0, "x": 50.0, "y": 0.0}, 400, "coordinate-out-of-range"),
    ("/value", {"plane": 0, "x": 0.0}, 400, "invalid-parameter"),
    ("/value", {"plane": 999, "x": 0.0, "y": 0.0}, 404, "no-such-plane"),
    ("/value", {"x": 0.0, "y": 0.0}, 422, "invalid-parameter"),
])
def test_bad_indices_and_coordinates_are_problems(env, path, params, status, kind):
    r = requests.get(env["view"] + path, params=params, headers=env["h"], timeout=60)
    assert r.status_code == status, r.text
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"].endswith("/" + kind) and body["status"] == status and body["detail"]


def test_views_are_authorised_like_results(env, tmp_path):
    from tests.server_fixtures import make_token

    url, job = env["url"], env["job"]
    r = requests.get(f"{url}/jobs/{job}/view/section", params={"axis": "xz", "y": 0}, timeout=60)
    assert r.status_code == 401 and "Bearer" in r.headers["www-authenticate"]
    bob = make_token(env["srv"].data_dir, "bob")
    for path in ("/view", "/view/planes/0", "/view/projection"):
        r = requests.get(f"{url}/jobs/{job}{path}", headers=auth(bob), timeout=60)
        assert r.status_code == 404 and r.json()["type"].endswith("/no-such-job"), r.text
    # a job that is no more: 410, like its files
    r = requests.post(f"{url}/processes/refocus/execution", headers=env["h"],
                      json=inputs(env["dataset"], [193.0]), timeout=60)
    other = r.json()["jobID"]
    env["client"].wait(other, progress=False, timeout=300)
    assert requests.get(f"{url}/jobs/{other}/view", headers=env["h"], timeout=60).ok
    requests.delete(f"{url}/jobs/{other}", headers=env["h"], timeout=60).raise_for_status()
    r = requests.get(f"{url}/jobs/{other}/view/planes/0", headers=env["h"], timeout=60)
    assert r.status_code == 410 and r.json()["type"].endswith("/job-dismissed")


def test_landing_page_says_whether_tokens_are_needed(env):
    assert requests.get(env["url"] + "/?f=json", timeout=60).json()["auth"] == "bearer"
