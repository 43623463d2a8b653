"""The service and the setup a dataset records, on a real ``cpi-cl serve`` (127.0.0.1): a job
submitted with no setup uses the dataset's (its file's or its upload's declaration) and says
so; a dataset that records none is refocused with nothing flipped; a hostile declaration is a
4xx problem and registers nothing.

Expected stacks are jobs of the same server with the flags written out (bit-identical: the
same worker and device), and the flipped and unflipped results differ, so that an equality is
not one of two stacks that ignore the flips."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
import requests

from cpi_cl.cli.main import main
from cpi_cl.files.dataset import load_dataset, save_dataset_npz
from cpi_cl.volumes.stack import load_stack_npz
from tests.server_fixtures import MODEL, auth, service_session, wait_until

TUS = {"Tus-Resumable": "1.0.0"}
Z = [192.0, 193.0, 195.0]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    with service_session(tmp_path_factory, "setup-service", "ada") as s:
        base = s["base"]
        rec = base / "recorded.npz"
        assert main(["simulate", "-o", str(rec), "--optics", "arbitrary-planes", "--f", "100",
                     "--za", "210", "--zb", "190", "--flip-b", "y", "--unit", "mm", "--layer",
                     "193:dots:0.15", "--shape-a", "10,10", "--shape-b", "10,10", "--pitch-a",
                     "0.2", "--pitch-b", "0.2", "--supersample", "1"]) == 0
        bare = save_dataset_npz(base / "bare.npz", load_dataset(rec).with_setup(None))
        yield {**s, "recorded": rec, "bare": bare, "url": s["srv"].url}


def b64(text: str) -> str:
    return base64.b64encode(text.encode()).decode()


def upload(env, data: bytes, filename: str = "gamma.npz", **meta: str) -> requests.Response:
    """A whole tus upload (create, one PATCH): the creation's answer when it is refused, else
    the PATCH's; a registered dataset's id is at the end of the creation's Location."""
    h = {**TUS, **auth(env["tok"])}
    pairs = ",".join(f"{k} {b64(v)}" for k, v in {"filename": filename, **meta}.items())
    r = requests.post(f"{env['url']}/uploads", headers={**h, "Upload-Length": str(len(data)),
                                                        "Upload-Metadata": pairs}, timeout=30)
    if r.status_code != 201:
        return r
    loc = r.headers["Location"]
    p = requests.patch(loc, data=data, timeout=60, headers={
        **h, "Upload-Offset": "0", "Content-Type": "application/offset+octet-stream"})
    p.dataset = loc.rsplit("/", 1)[-1]
    return p


def dataset(env, path, **meta: str) -> str:
    r = upload(env, path.read_bytes(), path.name, **meta)
    assert r.status_code == 204, r.text
    return r.dataset


def datasets(env) -> list[str]:
    r = requests.get(f"{env['url']}/datasets", headers=auth(env["tok"]), timeout=30)
    return [d["id"] for d in r.json()["datasets"]]


def submit(env, **inputs) -> requests.Response:
    return requests.post(f"{env['url']}/processes/refocus/execution",
                         json={"inputs": inputs}, headers=auth(env["tok"]), timeout=30)


def finished(env, **inputs):
    """Submit, wait (bounded) for success; the stack and its metadata."""
    r = submit(env, **inputs)
    assert r.status_code == 201, r.text
    job = r.json()["jobID"]

    def done():
        st = requests.get(f"{env['url']}/jobs/{job}", headers=auth(env["tok"]), timeout=30).json()
        return st if st["status"] in ("successful", "failed", "dismissed") else None

    st = wait_until(done, timeout=300, interval=0.1, what="the job")
    assert st["status"] == "successful", st
    r = requests.get(f"{env['url']}/jobs/{job}/results/stack.npz", headers=auth(env["tok"]),
                     timeout=60)
    assert r.status_code == 200
    path = env["base"] / f"{job}.npz"
    path.write_bytes(r.content)
    stack = load_stack_npz(path)
    assert st["manifest"]["meta"]["optics_setup_source"] == stack.meta["optics_setup_source"]
    return stack


def images(stack) -> list[np.ndarray]:
    return [np.asarray(p.image) for p in stack.planes]


def same(a, b) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(images(a), images(b), strict=True))


def test_a_job_with_no_setup_uses_the_datasets_and_says_so(env):
    recorded = dataset(env, env["recorded"])
    declared = dataset(env, env["bare"], setup=json.dumps(
        {"optics": {"model": "arbitrary-planes", "f": 100, "za": 210, "zb": 190},
         "flip_b": "y"}))
    bare = dataset(env, env["bare"])
    h = auth(env["tok"])
    for ds in (recorded, declared):  # the description shows the setup, canonical
        d = requests.get(f"{env['url']}/datasets/{ds}", headers=h, timeout=30).json()
        assert d["setup"] == {"setup": None, "optics": MODEL, "flip_a": "none", "flip_b": "y",
                              "aperture": None}
    assert "setup" not in requests.get(f"{env['url']}/datasets/{bare}", headers=h,
                                       timeout=30).json()

    explicit = finished(env, dataset=recorded, optics=MODEL, z=Z, flip_b="y")
    assert explicit.meta["optics_setup_source"] == "request"
    from_file = finished(env, dataset=recorded, optics=MODEL, z=Z)
    no_optics = finished(env, dataset=recorded, z=Z)  # the lengths are recorded too
    from_upload = finished(env, dataset=declared, optics=MODEL, z=Z)
    for stack in (from_file, no_optics, from_upload):
        assert stack.meta["optics_setup_source"] == "dataset"
        assert stack.meta["optics_flip_b"] == "y"
        assert same(stack, explicit)

    # no setup recorded: nothing flipped, the same as the flip removed by hand
    unflipped = finished(env, dataset=recorded, optics=MODEL, z=Z, flip_b="none")
    nothing = finished(env, dataset=bare, optics=MODEL, z=Z)
    assert nothing.meta["optics_setup_source"] == "none"
    assert (nothing.meta["optics_flip_a"], nothing.meta["optics_flip_b"]) == ("none", "none")
    assert same(nothing, unflipped) and not same(nothing, explicit)

    # another model than the recorded one, or no optics where none is recorded: 400
    clm = {"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32}
    for inputs, says in (({"dataset": recorded, "optics": clm, "z": [29.0]}, "records its setup"),
                         ({"dataset": bare, "z": Z}, "optics is required")):
        r = submit(env, **inputs)
        assert r.status_code == 400, r.text
        assert r.json()["type"].endswith("/invalid-parameter") and says in r.json()["detail"]


@pytest.mark.parametrize(("setup", "status"), [
    ("nope", 400), ('{"setup": 5}', 400), ('{"optics": {"model": "clm", "f": "30"}}', 400),
    ('{"setup": "authors-clm", "optics": {"model": "single-lens"}}', 400),
    ("x" * 3000, 400),
], ids=["unknown-name", "wrong-type", "string-length", "wrong-model", "huge"])
def test_a_hostile_declared_setup_in_the_upload_metadata_is_refused(env, setup, status):
    before = datasets(env)
    r = upload(env, env["bare"].read_bytes(), setup=setup)
    assert r.status_code == status, r.text
    problem = r.json()
    assert problem["type"].endswith("/invalid-metadata") and "setup" in problem["detail"]
    assert datasets(env) == before


@pytest.mark.parametrize("setup", [
    "nope", '{"setup": 5}', '{"optics": {"model": "clm", "ma": true}}',
    '{"setup": "' + "x" * 100_000 + '"}', '{"a":' + "[" * 4000,
], ids=["unknown-name", "wrong-type", "bool-length", "huge", "deep"])
def test_a_file_recording_a_hostile_setup_is_refused(env, setup):
    before = datasets(env)
    with np.load(env["bare"], allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    buf = io.BytesIO()
    np.savez(buf, **arrays, setup=np.asarray(setup))
    r = upload(env, buf.getvalue())
    assert r.status_code == 422, r.text
    assert r.json()["type"].endswith("/invalid-dataset")
    assert datasets(env) == before


@pytest.mark.parametrize("setup", ["nope", 7, {"setup": "single-lens"}, "x" * 10_000])
def test_a_hostile_setup_in_the_job_inputs_is_refused(env, setup):
    ds = datasets(env)[0] if datasets(env) else dataset(env, env["bare"])
    r = submit(env, dataset=ds, optics=MODEL, z=Z, setup=setup)
    assert r.status_code == 422, r.text
    assert r.json()["type"].endswith("/invalid-parameter")
