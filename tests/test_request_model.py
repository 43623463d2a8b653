"""One request, one plan: the HTTP body, the CLI flags and a batch manifest entry describe the
same refocus with the same :class:`cpi_cl.request.requests.RefocusRequest`, whose plan is built
once per
job, stored with it and read back by the worker; one z value goes from the HTTP body to the
EXR attribute ``cpi.z``; ``cpi-cl submit --unit`` reaches the results.

Real components: the ``cpi-cl`` argument parser, a real ``cpi-cl serve`` on 127.0.0.1 (PoCL
worker, SQLite store), a real TOML manifest planned by ``plan_batch``.
"""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest
import requests
from cpi_cl.server.store import Store, job_plan

from cpi_cl.cli.main import build_parser
from cpi_cl.cli.submit_cmd import inputs_from_args
from cpi_cl.clients.client import Client
from cpi_cl.distributed.manifest import plan_batch, read_manifest
from cpi_cl.errors import GeometryError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.model.geometry import AxisCoefficients
from cpi_cl.model.optics import (
    MAX_PLANES,
    MODELS,
    Aperture,
    ArbitraryPlanes,
    PlaneSpec,
    RefocusPlan,
    model_parameters,
    plan_from_dict,
    plan_from_json,
    plan_to_json,
)
from cpi_cl.request.requests import ERROR_KINDS, InputError, ReconstructRequest, RefocusRequest
from cpi_cl.request.schema import Optics as SchemaOptics
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import toml_manifest
from tests.server_fixtures import Server, auth, cli, dataset_file, make_token

F, ZA, ZB = 100.0, 210.0, 190.0
MODEL = {"model": "arbitrary-planes", "f": F, "za": ZA, "zb": ZB}
_AP = ArbitraryPlanes(F, ZA, ZB)
_A1, _B1 = _AP.coefficients(193.0)
_A2, _B2 = _AP.coefficients(197.0)
_P1, _P2 = _AP.aperture_coefficients()

#: (id, refocus flags, the service's inputs for the same refocus); a manifest entry is the
#: inputs as TOML keys
CASES = [
    ("model-z-list-aperture-flip",
     ["--f", "100", "--za", "210", "--zb", "190", "--z", "190,193.5,199", "--aperture", "50",
      "--flip-b", "y"],
     {"optics": MODEL, "z": [190.0, 193.5, 199.0], "aperture": 50.0, "flip_b": "y"}),
    ("model-z-range-descending",
     ["--optics", "arbitrary-planes", "--f", "100", "--za", "210", "--zb", "190",
      "--z-range", "200", "190", "-2.5"],
     {"optics": MODEL, "z_range": [200.0, 190.0, -2.5]}),
    ("clm-z-range-authors-setup",
     ["--setup", "authors-clm", "--f", "30", "--ma", "4.2", "--mb", "0.32", "--z-range", "28",
      "30", "0.5"],
     {"optics": {"model": "clm", "f": 30.0, "ma": 4.2, "mb": 0.32},
      "z_range": [28.0, 30.0, 0.5], "setup": "authors-clm"}),
    ("single-lens-setup-flip-over-it",
     ["--setup", "single-lens", "--f", "100", "--za", "210", "--zb", "190", "--z", "193,197",
      "--aperture", "50", "--flip-b", "y", "--flip-a", "none"],
     {"optics": {"model": "single-lens", "f": F, "za": ZA, "zb": ZB}, "z": [193.0, 197.0],
      "aperture": 50.0, "setup": "single-lens", "flip_b": "y", "flip_a": "none"}),
    ("explicit-coefficients-p-aperture",
     [f"--alpha={_A1!r},{_A2!r}", f"--beta={_B1!r},{_B2!r}", f"--p1={_P1!r}", f"--p2={_P2!r}",
      "--aperture", "40", "--z", "193,197"],
     {"optics": {"model": "explicit", "alpha": [_A1, _A2], "beta": [_B1, _B2]},
      "p": [_P1, _P2], "aperture": 40.0, "z": [193.0, 197.0]}),
    ("explicit-cd-transform",
     [f"--alpha={_A1!r}", f"--beta={_B1!r}", "--c", "0.25", "--d", "1"],
     {"optics": {"model": "explicit", "alpha": [_A1], "beta": [_B1]},
      "transform": [0.25, 1.0]}),
    ("grid-origin-edge-rotation-nearest-no-correction",
     ["--f", "100", "--za", "210", "--zb", "190", "--z", "195", "--transform", "rotation",
      "--grid-origin", "edge", "--interpolation", "nearest", "--no-correction", "--flip-a",
      "xy"],
     {"optics": MODEL, "z": [195.0], "transform": "rotation", "grid_origin": "edge",
      "interpolation": "nearest", "correction": False, "flip_a": "xy"}),
]
IDS = [c[0] for c in CASES]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    base = tmp_path_factory.mktemp("request")
    data = base / "data"
    tok = make_token(data, "alice")
    path, ds = dataset_file(base, 16)
    with Server(data, workers=1) as srv:
        dataset = Client(srv.url, tok).upload(path)
        yield {"srv": srv, "tok": tok, "base": base, "path": path, "ds": ds,
               "dataset": dataset, "db": data / "store.sqlite"}


def _post(env, inputs: dict) -> requests.Response:
    return requests.post(f"{env['srv'].url}/processes/refocus/execution",
                         json={"inputs": {"dataset": env["dataset"], **inputs}},
                         headers=auth(env["tok"]))


def _stored_plan(env, job_id: str) -> RefocusPlan:
    with sqlite3.connect(env["db"]) as c:
        (text,) = c.execute("SELECT plan FROM jobs WHERE id = ?", (job_id,)).fetchone()
    assert text, "the job's plan is stored with it"
    return plan_from_json(text)


def _args(command: str, flags: list[str]):
    return build_parser(command).parse_args([command, "d.npz", "-o", "s.exr", *flags])


def _wait(env, job_id: str) -> dict:
    c = Client(env["srv"].url, env["tok"])
    return c.wait(job_id, progress=False, poll=0.05, timeout=180)


@pytest.mark.parametrize("case", CASES, ids=IDS)
def test_http_cli_submit_and_manifest_give_the_same_plan(env, case, tmp_path):
    _, flags, inputs = case
    ds = load_dataset(env["path"])
    from_cli = RefocusRequest.from_args(_args("refocus", flags)).to_plan(ds)
    # cpi-cl submit maps the same flags to the service's inputs
    submitted = inputs_from_args(_args("submit", flags))
    from_submit = RefocusRequest.from_json({"dataset": "d", **submitted}).to_plan(ds)
    # the real service: the plan it stored with the job at submission
    r = _post(env, inputs)
    assert r.status_code == 201, r.text
    job = r.json()["jobID"]
    from_http = _stored_plan(env, job)
    # a batch manifest entry with the same keys, planned by plan_batch
    (tmp_path / "d.npz").write_bytes(env["path"].read_bytes())
    manifest = toml_manifest(tmp_path / "b.toml", [{"dataset": "d.npz", "output": "o.exr",
                                                     **inputs}])
    (batch_job,) = plan_batch(read_manifest(manifest), verify=False)
    assert from_cli == from_submit == from_http == batch_job.plan
    assert [p.z for p in from_http.planes] == [p.z for p in from_cli.planes]
    assert from_http.meta == from_cli.meta  # meta is not compared by ==
    requests.delete(f"{env['srv'].url}/jobs/{job}", headers=auth(env["tok"]))


def test_one_z_goes_from_the_http_body_to_the_exr_attribute(env, tmp_path):
    z = 193.171875  # exactly representable; not on any default grid
    r = _post(env, {"optics": MODEL, "z": [z], "aperture": 50.0, "flip_b": "y"})
    assert r.status_code == 201, r.text
    job = r.json()["jobID"]
    assert [p.z for p in _stored_plan(env, job).planes] == [z]
    assert _wait(env, job)["status"] == "successful"
    out = Client(env["srv"].url, env["tok"]).download(job, tmp_path / "s.exr")
    import OpenEXR

    (part,) = OpenEXR.File(str(out), separate_channels=True).parts
    assert part.header["cpi.z"].dtype == np.float64 and part.header["cpi.z"][0] == z
    assert read_stack(out).planes[0].z == z


def test_submit_unit_reaches_the_results(env, tmp_path):
    out = tmp_path / "um.exr"
    r = cli("submit", env["dataset"], "--dataset-id", "-o", str(out), "--server", env["srv"].url,
            "--token", env["tok"], "--f", "100", "--za", "210", "--zb", "190", "--z", "195",
            "--unit", "µm", "--json", "--quiet", timeout=180)
    assert r.returncode == 0, r.stderr[-3000:]
    job = json.loads(r.stdout.strip().splitlines()[-1])["job"]
    row = Store(env["db"]).job(job)
    assert json.loads(row["inputs"])["unit"] == "um"
    import OpenEXR

    (part,) = OpenEXR.File(str(out), separate_channels=True).parts
    assert part.header["cpi.unit"] == "um"
    assert read_stack(out).meta["unit"] == "um"


def test_a_job_queued_without_a_stored_plan_still_runs(env, tmp_path):
    """A server upgraded with jobs in its queue: their rows have no plan; the worker builds it
    from the inputs, and the result is the one a new job gets."""
    inputs = {"dataset": env["dataset"], "optics": MODEL, "z": [192.0, 196.0],
              "aperture": 50.0, "flip_b": "y"}
    body = RefocusRequest.from_json(inputs)
    store = Store(env["db"])
    old_id = "0" * 31 + "1"
    full = {**json.loads(json.dumps(body.parameters())), "dataset": env["dataset"]}
    store.create_job({"id": old_id, "user": "alice", "process": "refocus",
                      "dataset": env["dataset"], "inputs": json.dumps(full), "max_attempts": 3,
                      "idem_key": None, "request_hash": "old", "planes_total": 2}, 10)
    assert store.job(old_id)["plan"] is None
    new = _post(env, {k: v for k, v in inputs.items() if k != "dataset"}).json()["jobID"]
    assert _wait(env, old_id)["status"] == "successful"
    assert _wait(env, new)["status"] == "successful"
    c = Client(env["srv"].url, env["tok"])
    a = read_stack(c.download(old_id, tmp_path / "old.npz"))
    b = read_stack(c.download(new, tmp_path / "new.npz"))
    for pa, pb in zip(a.planes, b.planes, strict=True):
        assert pa.z == pb.z
        np.testing.assert_array_equal(pa.image, pb.image)
    assert job_plan(store.job(old_id), True) == job_plan(store.job(new), True)


def test_an_old_store_gets_the_plan_column(tmp_path):
    db = tmp_path / "old.sqlite"
    with sqlite3.connect(db) as c:  # the jobs table as the first release made it
        c.execute("CREATE TABLE jobs (id TEXT PRIMARY KEY, user TEXT NOT NULL, process TEXT NOT "
                  "NULL, dataset TEXT, inputs TEXT NOT NULL, status TEXT NOT NULL, reason TEXT, "
                  "message TEXT, progress INTEGER NOT NULL DEFAULT 0, planes_done INTEGER NOT "
                  "NULL DEFAULT 0, planes_total INTEGER, created REAL NOT NULL, started REAL, "
                  "finished REAL, updated REAL NOT NULL, attempt INTEGER NOT NULL DEFAULT 0, "
                  "lost INTEGER NOT NULL DEFAULT 0, max_attempts INTEGER NOT NULL, lease_owner "
                  "TEXT, lease_expires REAL, idem_key TEXT, request_hash TEXT, results TEXT, "
                  "UNIQUE (user, idem_key))")
        c.execute("INSERT INTO jobs (id, user, process, inputs, status, created, updated, "
                  "max_attempts) VALUES ('j', 'u', 'refocus', ?, 'accepted', 0, 0, 3)",
                  (json.dumps({"dataset": "d", "optics": MODEL, "z": [195.0]}),))
    store = Store(db)
    job = store.job("j")
    assert "plan" in job and job["plan"] is None
    want = RefocusRequest.from_json({"dataset": "d", "optics": MODEL, "z": [195.0]}).to_plan()
    assert job_plan(job, True) == want
    Store(db)  # opening it again changes nothing


def _random_plan(rng: np.random.Generator, four_d: bool, explicit: bool) -> RefocusPlan:
    def axis() -> AxisCoefficients:
        return AxisCoefficients(*(float(v) for v in rng.normal(size=4)))

    n = int(rng.integers(1, 6))
    planes = tuple(PlaneSpec(None if explicit else float(rng.normal() * 100), axis(),
                             axis() if four_d else None) for _ in range(n))
    ap = None
    if rng.random() < 0.7:
        p = [float(v) for v in rng.normal(size=4)]
        ap = Aperture(float(rng.random() + 0.1), p[0], p[1], *(p[2:] if four_d else (None,) * 2))
    return RefocusPlan(planes, ap, str(rng.choice(["linear", "nearest"])), bool(rng.random() < .5),
                       {"model": "explicit" if explicit else "clm", "f": float(rng.random())},
                       str(rng.choice(["centre", "edge"])))


def test_plans_round_trip_through_json_exactly(rng):
    for k in range(40):
        plan = _random_plan(rng, four_d=bool(k % 2), explicit=k % 3 == 0)
        back = plan_from_json(plan_to_json(plan))
        assert back == plan and back.meta == plan.meta
    with pytest.raises(GeometryError, match="stored refocus plan"):
        plan_from_json('{"format": "something-else"}')
    with pytest.raises(GeometryError, match="stored refocus plan"):
        plan_from_json("not json")
    with pytest.raises(GeometryError, match="malformed"):
        plan_from_dict({"format": "cpi-cl-plan/1", "planes": [{"z": 1.0}]})


def test_the_rules_are_the_same_from_every_entry_point(tmp_path):
    """z finite, the plane limit, z or z_range, a range that gives planes: one validation,
    one error kind, whichever way the request comes."""
    base = ["--f", "100", "--za", "210", "--zb", "190"]
    bad = [  # (flags, inputs, kind, message part)
        (["--z", "nan"], {"z": [float("nan")]}, "invalid-parameter", "finite"),
        (["--z-range", "0", "1", "0.00001"], {"z_range": [0.0, 1.0, 0.00001]},
         "invalid-parameter", f"the limit is {MAX_PLANES}"),
        (["--z-range", "5", "1", "1"], {"z_range": [5.0, 1.0, 1.0]}, "no-valid-plane",
         "gives no planes"),
        # a subnormal step and a span past the float range: (stop - start) / step is inf
        (["--z-range", "189", "190", "5e-324"], {"z_range": [189.0, 190.0, 5e-324]},
         "invalid-parameter", f"the limit is {MAX_PLANES}"),
        (["--z-range", "0", "1e308", "1e-10"], {"z_range": [0.0, 1e308, 1e-10]},
         "invalid-parameter", f"the limit is {MAX_PLANES}"),
        (["--z", "1", "--z-range", "1", "2", "1"], {"z": [1.0], "z_range": [1.0, 2.0, 1.0]},
         "invalid-parameter", "not both"),
        ([], {}, "invalid-parameter", "give the planes"),
        (["--z", "1", "--c", "1", "--d", "inf"], {"z": [1.0], "transform": [1.0, 1e309]},
         "invalid-parameter", "finite"),
    ]
    for flags, inputs, kind, says in bad:
        # at construction, or (numbers of the optics) when planned: InputError either way
        with pytest.raises(InputError, match=says) as e1:
            RefocusRequest.from_args(_args("refocus", [*base, *flags])).to_plan()
        entry = {"dataset": "d.npz", "output": "o.exr", "optics": MODEL, **inputs}
        errors = [e1.value]
        if not any(isinstance(v, float) and v != v for v in inputs.get("z", [])):
            # NaN is refused by the JSON schema already (no JSON number is NaN)
            with pytest.raises(InputError, match=says) as e2:
                RefocusRequest.from_json({"dataset": "d", "optics": MODEL, **inputs}).to_plan()
            with pytest.raises(InputError, match=says) as e3:
                RefocusRequest.from_manifest(entry, "job 1").to_plan()
            errors += [e2.value, e3.value]
        else:
            with pytest.raises(InputError, match="finite"):
                RefocusRequest.from_json({"dataset": "d", "optics": MODEL, **inputs})
        assert {e.kind for e in errors} == {kind}, (flags, [e.kind for e in errors])
        assert kind in ERROR_KINDS
    with pytest.raises(InputError, match=r"^job 2 \(x\): give either z or z_range"):
        RefocusRequest.from_manifest({"dataset": "d", "output": "o", "optics": MODEL,
                                      "z": [1.0], "z_range": [1, 2, 1]}, "job 2 (x)")
    # the CLI names its flags, JSON its fields
    with pytest.raises(InputError, match="--z-range"):
        RefocusRequest.from_args(_args("refocus", [*base, "--z-range", "5", "1", "1"]))
    with pytest.raises(InputError, match=r"z_range \["):
        RefocusRequest.from_json({"dataset": "d", "optics": MODEL, "z_range": [5, 1, 1]})
    # one limit for explicit coefficients too
    many = [0.5] * (MAX_PLANES + 1)
    with pytest.raises(InputError):
        RefocusRequest.from_json({"dataset": "d", "optics": {"model": "explicit",
                                                             "alpha": many, "beta": many}})


def test_requests_read_back_from_their_json():
    for _, flags, inputs in CASES:
        req = RefocusRequest.from_args(_args("refocus", flags))
        assert RefocusRequest.from_json({**req.to_json(), "dataset": "d"}) == \
            req.with_dataset("d")
        assert RefocusRequest.from_json({"dataset": "d", **inputs}) == req.with_dataset("d")
    rec = ReconstructRequest.from_json({"dataset": "f", "optics": MODEL, "z": [195.0],
                                        "roi_a": [0, 0, 8, 8], "roi_b": [8, 0, 8, 8],
                                        "binning": 2})
    assert ReconstructRequest.from_json(rec.to_json()) == rec
    assert rec.to_plan().planes[0].y is not None  # always 4D


def test_the_json_schema_names_the_library_models():
    """A new optics model goes into cpi_cl.model.optics.MODELS; the JSON schema must offer it with
    the same parameter names (and nothing else)."""
    import typing

    members = typing.get_args(typing.get_args(SchemaOptics)[0])
    schema = {}
    for m in members:
        (name,) = typing.get_args(m.model_fields["model"].annotation)
        schema[name] = tuple(k for k in m.model_fields if k != "model")
    assert set(schema) == {*MODELS, "explicit"}
    for name, cls in MODELS.items():
        assert schema[name] == model_parameters(cls), name
    assert schema["explicit"] == ("alpha", "beta")


def test_http_refuses_what_the_request_refuses(env):
    r = _post(env, {"optics": MODEL, "z_range": [0.0, 1.0, 0.00001]})
    assert r.status_code == 400 and r.json()["type"].endswith("invalid-parameter"), r.text
    assert f"the limit is {MAX_PLANES}" in r.json()["detail"]
    r = _post(env, {"optics": MODEL, "z": [1.0] * (MAX_PLANES + 1)})
    assert r.status_code == 422, r.text  # the schema says the same limit
