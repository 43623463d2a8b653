"""Generic OGC API - Processes clients work against a real ``cpi-cl serve`` unmodified: OWSLib
drives landing, conformance, processes, describe and a whole asynchronous job; every document
validates against the Part 1 (OGC 18-062r2) schemas in tests/ogc_schemas/."""

from __future__ import annotations

import json
import time
from datetime import datetime
from pathlib import Path

import jsonschema
import pytest
import requests
import yaml
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT4

from tests.server_fixtures import Server, auth, dataset_file, inputs, make_token

SCHEMAS = Path(__file__).resolve().parent / "ogc_schemas"
BASE_URI = "https://schemas.invalid/ogcapi-processes-1/1.0/"  # relative $refs resolve
#: Chromium's Accept for a page load (what tests/test_server_web.py's browser sends)
BROWSER_ACCEPT = ("text/html,application/xhtml+xml,application/xml;q=0.9,image/avif,"
                  "image/webp,image/apng,*/*;q=0.8,application/signed-exchange;v=b3;q=0.7")
OGC_REL = "http://www.opengis.net/def/rel/ogc/1.0/"
Z = [190.0, 195.0]


def _registry() -> Registry:
    resources = []
    for path in SCHEMAS.glob("*.yaml"):
        schema = {"id": BASE_URI + path.name, **yaml.safe_load(path.read_text())}
        resources.append((BASE_URI + path.name, Resource.from_contents(schema,
                                                                       default_specification=DRAFT4)))
    return Registry().with_resources(resources)


REGISTRY = _registry()
FORMATS = jsonschema.FormatChecker()


@FORMATS.checks("date-time", raises=ValueError)
def _rfc3339(value: object) -> bool:
    """RFC 3339 date-time: a 'T' between date and time, and an explicit offset or Z."""
    if not isinstance(value, str):
        return True
    if "T" not in value.upper() or not (value.endswith(("Z", "z")) or value[-6] in "+-"):
        raise ValueError(f"{value!r} has no 'T' or no offset")
    datetime.fromisoformat(value.replace("z", "Z").replace("Z", "+00:00"))
    return True


def check(doc: object, name: str) -> object:
    """``doc`` validated against the Part 1 schema ``name`` (``statusInfo``...)."""
    schema = REGISTRY.contents(BASE_URI + f"{name}.yaml")
    jsonschema.Draft4Validator(schema, registry=REGISTRY, format_checker=FORMATS).validate(doc)
    return doc


def links_of(doc: object) -> list[dict]:
    """Every link object anywhere in ``doc`` (a dict with an ``href``)."""
    if isinstance(doc, dict):
        return ([doc] if "href" in doc else []) + [x for v in doc.values() for x in links_of(v)]
    if isinstance(doc, list):
        return [x for v in doc for x in links_of(v)]
    return []


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ogc")
    data = tmp / "data"
    tok = make_token(data, "ogc")
    with Server(data) as srv:
        from cpi_cl.clients.client import Client

        dataset = Client(srv.url, tok).upload(dataset_file(tmp)[0], resume=False)
        yield {"url": srv.url, "tok": tok, "dataset": dataset, "srv": srv}


@pytest.fixture()
def owslib_processes(env):
    from owslib.ogcapi.processes import Processes

    return Processes(env["url"], headers=auth(env["tok"]))


def wait_done(get, job_id: str, timeout: float = 180.0) -> list[dict]:
    """Every status document seen while polling ``get(job_id)`` until the job ends."""
    seen, deadline = [], time.monotonic() + timeout
    while time.monotonic() < deadline:
        seen.append(get(job_id))
        if seen[-1]["status"] in ("successful", "failed", "dismissed"):
            return seen
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {seen[-1]['status']} after {timeout} s")


# --- OWSLib --------------------------------------------------------------------------------------
def test_owslib_reads_landing_conformance_processes_and_descriptions(env, owslib_processes):
    p = owslib_processes  # its constructor GETs / with Accept */*: JSON, not the web page
    check(p.response, "landingPage")
    rels = {link["rel"]: link for link in p.links}
    assert {"self", "service-desc", OGC_REL + "conformance", OGC_REL + "processes"} <= set(rels)
    conf = check(p.conformance(), "confClasses")["conformsTo"]
    assert "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core" in conf
    processes = p.processes()
    check({"processes": processes, "links": []}, "processList")
    assert {x["id"] for x in processes} == {"refocus", "reconstruct"}
    for summary in processes:
        desc = check(p.process(summary["id"]), "process")
        assert json.dumps(desc).count("$ref") == 0 and "$defs" not in json.dumps(desc)
        assert summary["available"] is desc["available"]  # announced alike in both documents
        assert set(desc["outputs"]) == {"stack", "previews", "depth"}


def test_service_desc_is_the_openapi_document_it_says(env, owslib_processes):
    desc = next(link for link in owslib_processes.links if link["rel"] == "service-desc")
    r = requests.get(desc["href"])
    assert r.status_code == 200 and r.headers["content-type"] == desc["type"]
    version = r.json()["openapi"]
    assert desc["type"] == ("application/vnd.oai.openapi+json;version="
                            + ".".join(version.split(".")[:2]))
    conf = requests.get(env["url"] + "/conformance").json()["conformsTo"]
    # Part 1 (1.0) has a conformance class for OpenAPI 3.0 only: no claim while serving 3.1
    assert version.startswith("3.0") or not any(c.endswith("/conf/oas30") for c in conf)


def test_owslib_runs_a_whole_job_and_every_document_is_valid(env, owslib_processes):
    p = owslib_processes
    body = inputs(env["dataset"], Z)["inputs"]
    st = check(p.execute("refocus", body, async_=True), "statusInfo")
    assert p.response_headers["Location"] == f"{env['url']}/jobs/{st['jobID']}"
    assert "started" not in st and "finished" not in st  # unknown yet: left out, never null
    seen = wait_done(lambda j: p._request(path=f"jobs/{j}"), st["jobID"])
    for doc in seen:
        check(doc, "statusInfo")
    final = seen[-1]
    assert final["status"] == "successful", final
    assert final["created"] <= final["started"] <= final["finished"]
    results_link = next(x for x in final["links"] if x["rel"] == OGC_REL + "results")
    results = check(requests.get(results_link["href"], headers=auth(env["tok"])).json(),
                    "results")
    assert set(results) <= set(p.process("refocus")["outputs"])  # declared outputs only
    assert [x["z"] for x in results["previews"]] == Z
    manifest = final["manifest"]  # what used to crowd the results document
    assert {"formats", "meta", "planes"} <= set(manifest) and "npz" in manifest["formats"]
    for link in links_of(results) + links_of(final):
        check(link, "link")
        assert "bytes" not in link
    stack = requests.get(results["stack"]["href"], headers=auth(env["tok"]))
    assert stack.status_code == 200 and len(stack.content) == results["stack"]["length"]


# --- documents -----------------------------------------------------------------------------------
def test_job_list_pages_with_next_and_prev(env):
    url, h = env["url"], auth(env["tok"])
    for _ in range(3):
        r = requests.post(f"{url}/processes/refocus/execution", json=inputs(env["dataset"], Z),
                          headers=h)
        assert r.status_code == 201, r.text
    every = check(requests.get(f"{url}/jobs", headers=h).json(), "jobList")["jobs"]
    assert len(every) >= 3
    first = check(requests.get(f"{url}/jobs", params={"limit": 2}, headers=h).json(), "jobList")
    rels = {x["rel"]: x["href"] for x in first["links"]}
    assert "next" in rels and "prev" not in rels and len(first["jobs"]) == 2
    ids = [j["jobID"] for j in first["jobs"]]
    while "next" in rels:
        page = check(requests.get(rels["next"], headers=h).json(), "jobList")
        rels = {x["rel"]: x["href"] for x in page["links"]}
        assert "prev" in rels and 1 <= len(page["jobs"]) <= 2
        ids += [j["jobID"] for j in page["jobs"]]
        assert len(ids) <= len(every)
    assert ids == [j["jobID"] for j in every]
    back = requests.get(rels["prev"], headers=h).json()
    assert [j["jobID"] for j in back["jobs"]] == ids[-len(page["jobs"]) - 2:-len(page["jobs"])]


@pytest.mark.parametrize("extra", [{"response": "raw"},
                                   {"subscriber": {"successUri": "http://127.0.0.1:9/done"}}])
def test_raw_response_and_callbacks_are_refused_with_501(env, extra):
    r = requests.post(f"{env['url']}/processes/refocus/execution",
                      json={**inputs(env["dataset"], Z), **extra}, headers=auth(env["tok"]))
    assert r.status_code == 501 and r.headers["content-type"] == "application/problem+json"
    assert check(r.json(), "exception")["status"] == 501


@pytest.mark.parametrize(("accept", "query", "html"), [
    ("*/*", "", False),
    (None, "", False),
    ("application/json", "", False),
    (BROWSER_ACCEPT, "", True),
    ("text/html", "", True),
    ("text/html;q=0.5, application/json", "", False),
    ("application/json", "?f=html", True),
    (BROWSER_ACCEPT, "?f=json", False),
])
def test_landing_page_json_unless_html_is_asked_for(env, accept, query, html):
    headers = {} if accept is None else {"Accept": accept}
    with requests.Session() as s:
        if accept is None:
            s.headers.pop("Accept", None)
        r = s.get(env["url"] + "/" + query, headers=headers)
    assert r.status_code == 200
    if html:
        assert r.headers["content-type"].startswith("text/html") and "<html" in r.text
    else:
        assert r.headers["content-type"] == "application/json"
        check(r.json(), "landingPage")


def test_dataset_created_is_rfc3339(env):
    doc = requests.get(f"{env['url']}/datasets/{env['dataset']}", headers=auth(env["tok"])).json()
    check({"jobID": "x", "status": "accepted", "type": "process", "created": doc["created"]},
          "statusInfo")


def test_the_schemas_catch_what_they_should():
    """The checks above can fail: the old documents' faults are refused."""
    bad = [({"jobID": "j", "status": "accepted", "type": "process", "started": None},
            "statusInfo"),
           ({"jobID": "j", "status": "accepted", "type": "process", "created": 1.7e9},
            "statusInfo"),
           ({"stack": {"href": "h"}, "formats": {"exr": {"href": "h"}}, "meta": {"a": "b"}},
            "results"),
           ({"id": "p", "version": "1", "inputs": {"o": {"schema": {
               "oneOf": [], "discriminator": {"mapping": {"a": "#/$defs/A"}}}}}}, "process")]
    for doc, name in bad:
        with pytest.raises(jsonschema.ValidationError):
            check(doc, name)
