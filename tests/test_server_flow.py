"""The full flow against a real server: tus upload (interrupted, resumed), submit, poll,
download; results over HTTP (ETag, Repr-Digest, Range); idempotency; the submit command."""

from __future__ import annotations

import base64
import hashlib
import sqlite3

import numpy as np
import pytest
import requests

from cpi_cl.clients.client import Client, file_sha256
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import (
    assert_same_stack,
    auth,
    cli,
    dataset_file,
    expected_plan,
    inputs,
    make_token,
    service_session,
    wait_until,
)

Z = np.arange(189.0, 203.5, 1.0)


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with service_session(tmp_path_factory, "flow", "alice", others=("bob",)) as s:
        yield s


@pytest.fixture(scope="module")
def finished(env):
    """One dataset uploaded (interrupted, then resumed) and one successful job."""
    base, tok = env["base"], env["tokens"]["alice"]
    url = env["srv"].url
    path, ds = dataset_file(base, 16)
    store = base / "tus-urls.json"
    first = Client(url, tok, url_store=store)
    half = path.stat().st_size // 2
    upload_id = first.upload(path, chunk_size=64 << 10, stop_at=half)
    head = requests.head(f"{url}/uploads/{upload_id}", headers={**auth(tok),
                                                               "Tus-Resumable": "1.0.0"})
    partial_offset = int(head.headers["Upload-Offset"])
    not_ready = requests.get(f"{url}/datasets/{upload_id}", headers=auth(tok))
    # a new client process: it finds the upload URL in its store and resumes there
    dataset_id = Client(url, tok, url_store=store).upload(path, chunk_size=64 << 10)
    body = inputs(dataset_id, Z)["inputs"]
    job = Client(url, tok).submit(body.pop("dataset"), **body)
    return {"ds": ds, "path": path, "upload_id": upload_id, "dataset": dataset_id, "job": job,
            "partial_offset": partial_offset, "not_ready": not_ready, "half": half}


def test_interrupted_upload_resumes_and_registers_the_dataset(env, finished):
    assert 0 < finished["partial_offset"] <= finished["half"] < finished["path"].stat().st_size
    nr = finished["not_ready"]
    assert nr.status_code == 404 and nr.headers["content-type"] == "application/problem+json"
    assert nr.json()["type"].endswith("dataset-not-ready")
    assert finished["dataset"] == finished["upload_id"]  # resumed, not a second upload
    desc = Client(env["srv"].url, env["tokens"]["alice"]).dataset(finished["dataset"])
    assert desc["shape"] == [16, 16, 16, 16]
    assert desc["sha256"] == file_sha256(finished["path"])
    assert desc["bytes"] == finished["path"].stat().st_size


def test_poll_shows_progress_and_the_downloads_equal_the_library(env, finished, tmp_path):
    c = Client(env["srv"].url, env["tokens"]["alice"])
    seen = []
    st = c.wait(finished["job"], progress=lambda s: seen.append((s["status"], s["progress"])),
                poll=0.02, timeout=120)
    assert st["status"] == "successful" and st["progress"] == 100
    assert st["planes"] == {"done": len(Z), "total": len(Z)}
    progress = [p for _, p in seen]
    assert progress == sorted(progress)
    assert {s for s, _ in seen} <= {"accepted", "running", "successful"}
    expected = refocus_stack(finished["ds"], expected_plan(Z), "opencl")
    assert_same_stack(load_stack_npz(c.download(finished["job"], tmp_path / "s.npz")), expected)
    formats = st["manifest"]["formats"]
    if "exr" not in formats:
        pytest.skip(f"no EXR writer on this server (formats: {sorted(formats)})")
    from cpi_cl.volumes.read import read_stack

    assert_same_stack(read_stack(c.download(finished["job"], tmp_path / "stack.exr")), expected)


def test_results_document_previews_and_depth(env, finished):
    tok = env["tokens"]["alice"]
    c = Client(env["srv"].url, tok)
    st = c.wait(finished["job"], progress=False, timeout=120)
    doc = c.results(finished["job"])
    assert doc["stack"]["href"].endswith(
        "/stack.exr" if "exr" in st["manifest"]["formats"] else ".npz")
    assert len(doc["previews"]) == len(Z)
    assert sorted(p["z"] for p in doc["previews"]) == list(Z)
    got = {}
    for link in [doc["previews"][0], doc["previews"][-1], doc["depth"]]:
        r = requests.get(link["href"], headers=auth(tok))
        assert r.status_code == 200 and r.headers["content-type"] == "image/png"
        assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
        assert r.headers["etag"] == f'"{hashlib.sha256(r.content).hexdigest()}"'
        got[link["href"]] = hashlib.sha256(r.content).hexdigest()
    # written on the first download: the document now gives their digests
    doc = c.results(finished["job"])
    for link in [doc["previews"][0], doc["previews"][-1], doc["depth"]]:
        assert link["sha256"] == got[link["href"]]


def test_result_download_etag_digest_range(env, finished):
    tok = env["tokens"]["alice"]
    url = env["srv"].url
    Client(url, tok).wait(finished["job"], progress=False, timeout=120)
    target = f"{url}/jobs/{finished['job']}/results/stack.npz"
    full = requests.get(target, headers=auth(tok))
    assert full.status_code == 200
    digest = hashlib.sha256(full.content).digest()
    assert full.headers["repr-digest"] == f"sha-256=:{base64.b64encode(digest).decode()}:"
    assert full.headers["etag"] == f'"{digest.hex()}"'
    assert full.headers["accept-ranges"] == "bytes"
    part = requests.get(target, headers={**auth(tok), "Range": "bytes=100-1099"})
    assert part.status_code == 206
    assert part.content == full.content[100:1100]
    assert part.headers["content-range"] == f"bytes 100-1099/{len(full.content)}"
    assert part.headers["repr-digest"] == full.headers["repr-digest"]
    tail = requests.get(target, headers={**auth(tok), "Range": "bytes=-10"})
    assert tail.status_code == 206 and tail.content == full.content[-10:]
    same = requests.get(target, headers={**auth(tok), "If-None-Match": full.headers["etag"]})
    assert same.status_code == 304 and same.content == b""
    bad = requests.get(target, headers={**auth(tok), "Range": f"bytes={len(full.content)}-"})
    assert bad.status_code == 416
    assert bad.headers["content-type"] == "application/problem+json"
    assert bad.headers["content-range"] == f"bytes */{len(full.content)}"
    by_format = requests.get(f"{url}/jobs/{finished['job']}/results", params={"f": "npz"},
                             headers=auth(tok))
    assert by_format.content == full.content
    head = requests.head(target, headers=auth(tok))
    assert head.status_code == 200 and head.headers["etag"] == full.headers["etag"]


def test_idempotency_key_returns_the_same_job(env, finished):
    tok, url = env["tokens"]["alice"], env["srv"].url
    body = inputs(finished["dataset"], [190.0, 195.0])
    key = {"Idempotency-Key": "run-42", **auth(tok)}
    a = requests.post(f"{url}/processes/refocus/execution", json=body, headers=key)
    b = requests.post(f"{url}/processes/refocus/execution", json=body, headers=key)
    assert a.status_code == 201 and b.status_code == 200
    assert a.json()["jobID"] == b.json()["jobID"]
    assert a.headers["location"] == b.headers["location"] == f"{url}/jobs/{a.json()['jobID']}"
    other = inputs(finished["dataset"], [191.0])
    c = requests.post(f"{url}/processes/refocus/execution", json=other, headers=key)
    assert c.status_code == 422 and c.json()["type"].endswith("idempotency-key-reused")
    # the same key from another user is another user's own request
    d = requests.post(f"{url}/processes/refocus/execution", json=body,
                      headers={"Idempotency-Key": "run-42", **auth(env["tokens"]["bob"])})
    assert d.status_code == 404  # bob cannot see alice's dataset
    Client(url, tok).wait(a.json()["jobID"], progress=False, timeout=120)


def test_submit_command_writes_the_library_stack(env, finished, tmp_path):
    out = tmp_path / "cli.npz"
    r = cli("submit", str(finished["path"]), "--f", "100", "--za", "210", "--zb", "190",
            "--z", "190,194,198", "--aperture", "50", "--flip-b", "y", "-o", str(out),
            "--server", env["srv"].url, "--token", env["tokens"]["alice"], "--quiet",
            timeout=180)
    assert r.returncode == 0, r.stderr
    expected = refocus_stack(finished["ds"], expected_plan([190.0, 194.0, 198.0]), "opencl")
    assert_same_stack(load_stack_npz(out), expected)


def test_tokens_are_stored_hashed(env):
    db = sqlite3.connect(env["srv"].data_dir / "store.sqlite")
    rows = db.execute("SELECT id, secret_hash FROM tokens").fetchall()
    db.close()
    for tok in env["tokens"].values():
        secret = tok.split("_", 2)[2]
        assert all(secret not in h and secret not in i for i, h in rows)
        assert hashlib.sha256(secret.encode()).hexdigest() in [h for _, h in rows]


def test_health_and_metrics(env, finished):
    url = env["srv"].url
    Client(url, env["tokens"]["alice"]).wait(finished["job"], progress=False, timeout=120)
    assert requests.get(url + "/livez").json() == {"status": "ok"}
    admin = auth(make_token(env["srv"].data_dir, "ops", admin=True))  # checks, metrics: admin
    assert requests.get(url + "/readyz").json() == {"status": "ready"}
    ready = requests.get(url + "/readyz", headers=admin).json()
    assert ready["status"] == "ready" and ready["checks"]["device"]["devices"]
    text = wait_until(lambda: (t := requests.get(url + "/metrics", headers=admin).text)
                      and 'cpi_cl_jobs{status="successful"}' in t and t, what="metrics")
    values = {line.split(" ")[0]: float(line.split(" ")[1]) for line in text.splitlines()
              if line and not line.startswith("#")}
    assert values['cpi_cl_jobs{status="successful"}'] >= 1
    assert values["cpi_cl_upload_bytes_total"] >= finished["path"].stat().st_size
    assert "cpi_cl_queue_depth" in values
    assert values["cpi_cl_job_duration_seconds_count"] >= 1


def test_demo_through_the_service(tmp_path):
    """``cpi-cl demo --service``: embedded server, client upload, submit, download, stop."""
    import json

    from cpi_cl.scenes.demo import demo_dataset, demo_plan
    from cpi_cl.volumes.read import read_stack

    r = cli("demo", "--service", "--size", "16", "--out", str(tmp_path), "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["status"] == "successful"
    expected = refocus_stack(demo_dataset(16), demo_plan(), "opencl")
    assert_same_stack(read_stack(summary["output"]), expected)


def test_reconstruct_correlates_frames_then_refocuses(env, tmp_path, rng):
    from cpi_cl.server.processes import reconstruct_available

    if not reconstruct_available():
        pytest.skip("cpi_cl.correlation is not installed: no reconstruct process")
    from cpi_cl.correlation.correlator import correlate_arrays
    from cpi_cl.model.layout import Binning, Roi

    frames = rng.poisson(5.0, (300, 8, 16)).astype(np.uint16)
    path = tmp_path / "frames.npy"
    np.save(path, frames)
    c = Client(env["srv"].url, env["tokens"]["bob"])
    dataset = c.upload(path, resume=False, metadata={
        "kind": "frames", "roi_a": "0,0,8,8", "roi_b": "8,0,8,8", "pitch": "0.2"})
    assert c.dataset(dataset)["kind"] == "frames"
    z = [190.0, 196.0, 202.0]
    job = c.submit(dataset, process="reconstruct", z=z, flip_b="y", aperture=50.0,
                   optics={"model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0})
    c.wait(job, progress=False, timeout=180)
    got = load_stack_npz(c.download(job, tmp_path / "r.npz"))
    gamma = correlate_arrays(frames, roi_a=Roi(0, 0, 8, 8), roi_b=Roi(8, 0, 8, 8),
                             bin_a=Binning(1, 1), bin_b=Binning(1, 1), pitch_a=0.2,
                             pitch_b=0.2).to_dataset()
    assert_same_stack(got, refocus_stack(gamma, expected_plan(z), "opencl"))


def test_bad_data_fails_the_job_with_reason_bad_input(env, tmp_path):
    from cpi_cl.files.dataset import Dataset, save_dataset_npz

    g = np.ones((6, 6, 6, 6), np.float32)
    ds = Dataset.create(g, 0.2, 0.2)
    g[1, 2, 3, 4] = np.nan  # the header is fine; the data is not
    path = save_dataset_npz(tmp_path / "nan.npz", Dataset(g, ds.pitch_a, ds.pitch_b))
    c = Client(env["srv"].url, env["tokens"]["bob"])
    job = c.submit(c.upload(path, resume=False), z=[195.0],
                   optics={"model": "arbitrary-planes", "f": 100.0, "za": 210.0, "zb": 190.0})
    with pytest.raises(Exception, match="bad-input"):
        c.wait(job, progress=False, timeout=120)
    st = c.status(job)
    assert st["status"] == "failed" and st["reason"] == "bad-input" and "NaN" in st["message"]
    r = requests.get(f"{env['srv'].url}/jobs/{job}/results", headers=auth(env["tokens"]["bob"]))
    assert r.status_code == 404 and r.json()["reason"] == "bad-input"


def test_unequal_z_steps_give_the_per_plane_formats_and_say_why_not_the_cubes(env, finished):
    """OME-TIFF/OME-Zarr need a regular z grid; a job with irregular z still succeeds with EXR
    and npz, and its results document names the skipped formats and the reason."""
    tok, url = env["tokens"]["alice"], env["srv"].url
    z = [190.0, 191.0, 195.0]
    body = inputs(finished["dataset"], z)["inputs"]
    client = Client(url, tok)
    job = client.submit(body.pop("dataset"), **body)
    status = client.wait(job, progress=False, timeout=120)
    assert status["status"] == "successful", status
    results = status["manifest"]  # the job's document: every format, and why one is missing
    assert "exr" in results["formats"] and "npz" in results["formats"]
    assert "ome-tiff" not in results["formats"]
    assert set(results.get("skipped_formats", {})) == {"ome-tiff", "ome-zarr"}
    got = requests.get(f"{url}/jobs/{job}/results/stack.npz", headers=auth(tok))
    assert got.status_code == 200


def test_the_progress_bar_counts_planes(env, finished, capsys):
    """The client's bar is in planes (``15/15 … plane/s``), not a percentage whose rate read
    "390%/s"."""
    url, tok = env["srv"].url, env["tokens"]["alice"]
    Client(url, tok).wait(finished["job"], progress=True, timeout=120)
    err = capsys.readouterr().err.replace("\r", "\n")
    total = Client(url, tok).status(finished["job"])["planes"]["total"]
    assert f"{total}/{total}" in err and "plane" in err and "%/s" not in err, err[-500:]


def test_demo_through_the_service_names_every_file_it_wrote(tmp_path):
    r = cli("demo", "--service", "--size", "12", "--out", str(tmp_path), timeout=180)
    assert r.returncode == 0, r.stderr
    written = sorted(p.name for p in tmp_path.iterdir())
    assert written == ["dataset.npz", "stack.exr"], written
    for name in written:
        assert str(tmp_path / name) in r.stdout, r.stdout
