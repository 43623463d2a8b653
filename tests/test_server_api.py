"""The OGC processes/jobs API: descriptions, every bad submission refused with a specific 4xx
problem, results not ready, per-user job limit, shared-storage registration."""

from __future__ import annotations

import io
import os

import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client
from tests.server_fixtures import MODEL, Server, auth, dataset_file, inputs, make_token

OGC = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/"


def problem(r: requests.Response, status: int, kind: str) -> dict:
    assert r.status_code == status, (r.status_code, r.text)
    assert r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["status"] == status and body["type"].endswith("/" + kind), body
    return body


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    base = tmp_path_factory.mktemp("api")
    data, shared = base / "data", base / "shared"
    shared.mkdir()
    tok = make_token(data, "alice")
    # no workers: accepted jobs stay queued, so "not ready" and the job limit can be seen
    with Server(data, "--shared-root", str(shared), "--max-active-jobs", "3",
                "--max-dataset-bytes", str(64 << 20), workers=0) as srv:
        path, _ = dataset_file(base, 12)
        dataset = Client(srv.url, tok).upload(path, resume=False)
        yield {"url": srv.url, "tok": tok, "dataset": dataset, "shared": shared, "base": base,
               "bob": make_token(data, "bob")}


def post(env, body, process: str = "refocus", tok: str | None = None, **kw):
    return requests.post(f"{env['url']}/processes/{process}/execution", json=body,
                         headers=auth(tok or env["tok"]), **kw)


def test_process_list_and_descriptions(env):
    procs = requests.get(env["url"] + "/processes").json()["processes"]
    assert {p["id"] for p in procs} >= {"refocus", "reconstruct"}
    d = requests.get(env["url"] + "/processes/refocus").json()
    assert {"dataset", "optics", "z", "z_range", "transform", "aperture", "correction"} <= \
        set(d["inputs"])
    assert d["inputs"]["dataset"]["minOccurs"] == 1
    assert "async-execute" in d["jobControlOptions"]
    problem(requests.get(env["url"] + "/processes/nope"), 404, "no-such-process")
    assert requests.get(env["url"] + "/openapi.json").json()["paths"]["/jobs/{job_id}"]
    assert requests.get(env["url"] + "/docs").status_code == 200
    conf = requests.get(env["url"] + "/conformance").json()["conformsTo"]
    assert any(c.endswith("/conf/core") for c in conf)
    landing = requests.get(env["url"] + "/", headers={"Accept": "application/json"}).json()
    assert {"service-desc", "self"} <= {link["rel"] for link in landing["links"]}
    assert "<html" in requests.get(env["url"] + "/", headers={"Accept": "text/html"}).text


def test_submission_answers_201_with_location_and_status_info(env):
    r = post(env, inputs(env["dataset"], [190.0, 195.0]))
    assert r.status_code == 201
    st = r.json()
    assert r.headers["location"] == f"{env['url']}/jobs/{st['jobID']}"
    assert st["status"] == "accepted" and st["progress"] == 0 and st["processID"] == "refocus"
    assert st["created"].endswith("Z") and "started" not in st
    not_ready = requests.get(f"{env['url']}/jobs/{st['jobID']}/results", headers=auth(env["tok"]))
    body = problem(not_ready, 404, "result-not-ready")
    assert body["type"] == OGC + "result-not-ready"
    problem(requests.get(f"{env['url']}/jobs/{st['jobID']}/results/stack.npz",
                         headers=auth(env["tok"])), 404, "result-not-ready")
    listed = requests.get(f"{env['url']}/jobs", headers=auth(env["tok"]),
                          params={"status": "accepted", "processID": "refocus"}).json()
    assert st["jobID"] in [j["jobID"] for j in listed["jobs"]]
    gone = requests.delete(f"{env['url']}/jobs/{st['jobID']}", headers=auth(env["tok"])).json()
    assert gone["status"] == "dismissed" and gone["reason"] == "cancelled"


@pytest.mark.parametrize("body, status, kind", [
    ({"inputs": {"optics": MODEL, "z": [190.0]}}, 422, "invalid-parameter"),
    ({"inputs": {"dataset": "X", "optics": {"model": "thin-lens"}, "z": [1.0]}}, 422,
     "invalid-parameter"),
    ({"inputs": {"dataset": "X", "optics": MODEL, "z": []}}, 422, "invalid-parameter"),
    ({"inputs": {"dataset": "X", "optics": MODEL, "z": [1.0], "aperture": -1}}, 422,
     "invalid-parameter"),
    ({"inputs": {"dataset": "X", "optics": MODEL, "z": [1.0], "transform": "spin"}}, 422,
     "invalid-parameter"),
    ({"inputs": {"dataset": "X", "optics": MODEL, "z": [1.0]}, "extra": 1}, 422,
     "invalid-parameter"),
])
def test_schema_violations(env, body, status, kind):
    problem(post(env, body), status, kind)


def test_bad_submissions(env):
    ds = env["dataset"]
    r = requests.post(f"{env['url']}/processes/refocus/execution", data=b'{"inputs": {',
                      headers={**auth(env["tok"]), "Content-Type": "application/json"})
    problem(r, 400, "malformed-json")
    r = requests.post(f"{env['url']}/processes/refocus/execution",
                      data=b'{"inputs": {"dataset": "%s", "optics": {"model": "clm", "f": 1, '
                           b'"ma": 1, "mb": 1}, "z": [NaN]}}' % ds.encode(),
                      headers={**auth(env["tok"]), "Content-Type": "application/json"})
    problem(r, 422, "invalid-parameter")
    problem(post(env, inputs(ds, [190.0]), process="nope"), 404, "no-such-process")
    problem(post(env, inputs("0" * 32, [190.0])), 404, "no-such-dataset")
    problem(post(env, inputs(ds, [190.0]), tok=env["bob"]), 404, "no-such-dataset")
    body = inputs(ds, [190.0])
    del body["inputs"]["z"]
    body["inputs"]["z_range"] = [200.0, 190.0, 1.0]
    problem(post(env, body), 400, "no-valid-plane")
    body["inputs"]["z_range"] = [190.0, 200.0, 0.0]
    problem(post(env, body), 400, "no-valid-plane")
    body["inputs"]["z"] = [190.0]
    problem(post(env, body), 400, "invalid-parameter")  # z and z_range together
    degenerate = {"inputs": {"dataset": ds, "optics": {"model": "explicit", "alpha": [0.0],
                                                       "beta": [0.0]}, "transform": "shear-a"}}
    problem(post(env, degenerate), 400, "no-valid-plane")
    same_planes = inputs(ds, [190.0])
    same_planes["inputs"]["optics"] = {**MODEL, "zb": 210.0}
    problem(post(env, same_planes), 400, "invalid-parameter")
    problem(requests.get(f"{env['url']}/jobs", headers=auth(env["tok"]),
                         params={"status": "done"}), 422, "invalid-parameter")
    problem(requests.get(f"{env['url']}/jobs", headers=auth(env["tok"]), params={"limit": 0}),
            422, "invalid-parameter")
    problem(requests.get(f"{env['url']}/jobs/nope", headers=auth(env["tok"])), 404, "no-such-job")
    problem(requests.get(f"{env['url']}/no/such/path"), 404, "not-found")
    problem(requests.put(f"{env['url']}/jobs"), 405, "method-not-allowed")


def test_oversized_json_bodies_are_refused(env):
    huge = b'{"inputs": {"z": [' + b"1.0," * (1_200_000) + b'1.0]}}'
    r = requests.post(f"{env['url']}/processes/refocus/execution", data=huge,
                      headers={**auth(env["tok"]), "Content-Type": "application/json"})
    problem(r, 413, "body-too-large")


def test_per_user_job_limit(env):
    accepted = []
    for k in range(5):
        r = post(env, inputs(env["dataset"], [190.0 + k]))
        if r.status_code != 201:
            body = problem(r, 429, "too-many-jobs")
            assert int(r.headers["retry-after"]) > 0 and "limit 3" in body["detail"]
            break
        accepted.append(r.json()["jobID"])
    assert len(accepted) == 3
    for j in accepted:
        requests.delete(f"{env['url']}/jobs/{j}", headers=auth(env["tok"]))
    assert post(env, inputs(env["dataset"], [190.0])).status_code == 201


def test_shared_storage_registration(env):
    url, tok, shared = env["url"], env["tok"], env["shared"]
    path, _ = dataset_file(shared, 8, "scan.npz")
    r = requests.post(f"{url}/datasets", json={"path": "scan.npz"}, headers=auth(tok))
    assert r.status_code == 201, r.text
    d = r.json()
    assert d["shape"] == [8, 8, 8, 8] and d["source"] == "shared"
    assert r.headers["location"].endswith(f"/datasets/{d['id']}")
    assert requests.post(f"{url}/datasets", json={"path": str(path)},
                         headers=auth(tok)).status_code == 201
    outside, _ = dataset_file(env["base"], 8, "private.npz")
    os.symlink(outside, shared / "link.npz")
    for p in ("../private.npz", str(outside), "link.npz", "/etc/passwd"):
        problem(requests.post(f"{url}/datasets", json={"path": p}, headers=auth(tok)), 403,
                "path-outside-shared-root")
    problem(requests.post(f"{url}/datasets", json={"path": "missing.npz"}, headers=auth(tok)),
            400, "not-a-file")
    buf = io.BytesIO()
    np.save(buf, np.zeros((4, 4, 4, 4), np.float32))
    (shared / "short.npy").write_bytes(buf.getvalue()[:-100])
    problem(requests.post(f"{url}/datasets", json={"path": "short.npy", "pitch_a": 0.2,
                                                   "pitch_b": 0.2}, headers=auth(tok)),
            422, "invalid-dataset")
    np.save(shared / "frames.npy", np.zeros((5, 8, 16), np.uint16))
    fr = requests.post(f"{url}/datasets", json={"path": "frames.npy", "kind": "frames",
                                                "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8]},
                       headers=auth(tok))
    assert fr.status_code == 201, fr.text
    problem(post(env, inputs(fr.json()["id"], [190.0])), 400, "wrong-dataset-kind")
    problem(requests.post(f"{url}/datasets", json={"path": "frames.npy", "kind": "frames",
                                                   "roi_a": [0, 0, 8, 9]}, headers=auth(tok)),
            422, "invalid-dataset")
    # deleting a shared dataset forgets it but leaves the file alone
    assert requests.delete(f"{url}/datasets/{d['id']}", headers=auth(tok)).status_code == 204
    assert path.exists()
    problem(requests.get(f"{url}/datasets/{d['id']}", headers=auth(tok)), 404, "no-such-dataset")


def test_shared_registration_has_the_upload_limits_and_carries_a_unit(env):
    """A file on shared storage is as untrusted as an upload: the uncompressed-size limit holds
    (a sparse 340 MB .npy against --max-dataset-bytes 64 MiB), and its unit can be given."""
    url, tok, shared = env["url"], env["tok"], env["shared"]
    big = shared / "big.npy"
    with open(big, "wb") as fh:
        np.lib.format.write_array_header_1_0(
            fh, {"descr": "<f4", "fortran_order": False, "shape": (96, 96, 96, 96)})
        fh.truncate(fh.tell() + 96 ** 4 * 4)
    problem(requests.post(f"{url}/datasets", json={"path": "big.npy", "pitch_a": 0.2,
                                                   "pitch_b": 0.2}, headers=auth(tok)),
            422, "invalid-dataset")
    np.savez(shared / "um.npz", gamma=np.ones((6, 6, 6, 6), np.float32), pitch_a=13.0,
             pitch_b=13.0)  # says no unit
    r = requests.post(f"{url}/datasets", json={"path": "um.npz", "unit": "um"},
                      headers=auth(tok))
    assert r.status_code == 201, r.text
    got = requests.get(f"{url}/datasets/{r.json()['id']}", headers=auth(tok)).json()
    assert got.get("unit", got.get("info", {}).get("unit")) == "um", got


def test_the_page_has_an_icon_and_labels_its_times_utc(env):
    """Issue 15: a favicon (no 404 in every browser tab) and times said to be UTC."""
    url = env["url"]
    page = requests.get(f"{url}/?f=html", timeout=30)
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert 'rel="icon" href="/static/favicon.svg"' in page.text
    assert "created (UTC)" in page.text
    icon = requests.get(f"{url}/static/favicon.svg", timeout=30)
    assert icon.status_code == 200 and icon.headers["content-type"].startswith("image/svg+xml")
    assert icon.text.lstrip().startswith("<svg")
