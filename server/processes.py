"""The processes (OGC API - Processes): execute requests and process descriptions.

The inputs of each process are the library's request schema (:mod:`cpi_cl.request.schema`, the
shape of :class:`cpi_cl.request.requests.RefocusRequest`), which means exactly what the ``cpi-cl
refocus``
flags mean.
"""

from __future__ import annotations

import importlib.util
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, WithJsonSchema
from pydantic.json_schema import SkipJsonSchema

from cpi_cl.request.schema import ReconstructInputs, RefocusInputs
from cpi_cl.volumes.results import FORMATS, available_formats


class Subscriber(BaseModel):
    """Part 1's callback URIs (subscriber.yaml): accepted as a shape, refused with 501."""

    successUri: str  # noqa: N815 (OGC names)
    inProgressUri: str | None = None  # noqa: N815
    failedUri: str | None = None  # noqa: N815


class _Execute(BaseModel):
    """The OGC execute request (execute.yaml) less its inputs: ``response`` ``raw`` and a
    ``subscriber`` parse, so that they are refused with the standard's 501, not a 422. The
    OpenAPI document offers neither (only what the service does)."""

    model_config = ConfigDict(extra="forbid")
    outputs: dict | None = None
    response: Annotated[Literal["document", "raw"] | None, WithJsonSchema(
        {"anyOf": [{"enum": ["document"], "type": "string"}, {"type": "null"}],
         "description": "document (the default); raw is refused with 501"})] = None
    subscriber: SkipJsonSchema[Subscriber | None] = None


class RefocusRequest(_Execute):
    """``POST /processes/refocus/execution`` body (OGC execute request)."""

    inputs: RefocusInputs


class ReconstructRequest(_Execute):
    """``POST /processes/reconstruct/execution`` body (OGC execute request)."""

    inputs: ReconstructInputs


PROCESSES = {
    "refocus": {
        "title": "Refocus a correlation dataset into a 3D stack",
        "description": "Refocus Gamma onto the requested planes (the cpi-cl refocus command).",
        "model": RefocusInputs,
        "kind": "gamma",
    },
    "reconstruct": {
        "title": "Correlate camera frames, then refocus",
        "description": "Correlate a [t, y, x] frame stack into Gamma on the two ROIs, then "
                       "refocus it onto the requested planes.",
        "model": ReconstructInputs,
        "kind": "frames",
    },
}


def reconstruct_available() -> bool:
    """True once the frame-correlation module is installed."""
    try:
        return importlib.util.find_spec("cpi_cl.correlation.correlator") is not None
    except ImportError:
        return False


def process_available(pid: str) -> bool:
    """Whether this server runs ``pid`` now: what every process's ``available`` announces, and
    what execution checks (501 when False)."""
    return reconstruct_available() if pid == "reconstruct" else True


def ogc_schema(schema: dict) -> dict:
    """A pydantic (JSON Schema 2020-12) schema as the OpenAPI 3.0 schema object that a Part 1
    (1.0) process description holds (schema.yaml): ``$ref``s to ``$defs`` inlined and the
    ``$defs`` and ``discriminator`` (whose mapping names ``#/$defs/...``, there no more) dropped;
    ``const`` as a one-value ``enum``; ``anyOf [X, null]`` as X with ``nullable``; a numeric
    ``exclusiveMinimum``/``exclusiveMaximum`` as the bound with the boolean flag."""
    defs = schema.get("$defs", {})

    def walk(node):
        if isinstance(node, list):
            return [walk(v) for v in node]
        if not isinstance(node, dict):
            return node
        if "$ref" in node:
            extra = {k: v for k, v in node.items() if k != "$ref"}
            return walk({**defs[node["$ref"].rsplit("/", 1)[-1]], **extra})
        out = {}
        for k, v in node.items():
            if k in ("$defs", "discriminator"):
                continue
            if k == "const":
                out["enum"] = [v]
            elif k in ("exclusiveMinimum", "exclusiveMaximum") and not isinstance(v, bool):
                out["minimum" if k == "exclusiveMinimum" else "maximum"] = v
                out[k] = True
            else:
                out[k] = walk(v)
        branches = out.get("anyOf")
        if branches and {"type": "null"} in branches:
            rest = [b for b in branches if b != {"type": "null"}]
            del out["anyOf"]
            out = {**(rest[0] if len(rest) == 1 else {"anyOf": rest}), **out, "nullable": True}
        return out

    return walk(schema)


def describe(pid: str, base: str, summary: bool = False) -> dict:
    """The OGC process (summary) document."""
    spec = PROCESSES[pid]
    doc = {
        "id": pid,
        "title": spec["title"],
        "description": spec["description"],
        "version": "1.0.0",
        "jobControlOptions": ["async-execute"],
        "outputTransmission": ["reference"],
        "links": [
            {"href": f"{base}/processes/{pid}", "rel": "self", "type": "application/json"},
            {"href": f"{base}/processes/{pid}/execution",
             "rel": "http://www.opengis.net/def/rel/ogc/1.0/execute", "type": "application/json"},
        ],
    }
    doc["available"] = process_available(pid)
    if summary:
        return doc
    schema = ogc_schema(spec["model"].model_json_schema())
    required = set(schema.get("required", ()))
    doc["inputs"] = {
        name: {"title": prop.get("title", name), "description": prop.get("description", ""),
               "schema": prop, "minOccurs": 1 if name in required else 0, "maxOccurs": 1}
        for name, prop in schema["properties"].items()
    }
    # the results document holds exactly these; the job's document lists every format
    stack_type = FORMATS["exr" if "exr" in available_formats() else "npz"][2]
    png = {"type": "string", "contentEncoding": "binary", "contentMediaType": "image/png"}
    doc["outputs"] = {
        "stack": {"title": "refocused stack",
                  "description": "EXR when this server writes it, else npz (the job's "
                                 "manifest links every format)",
                  "schema": {"type": "string", "contentEncoding": "binary",
                             "contentMediaType": stack_type}},
        "previews": {"title": "one PNG per plane, ascending z",
                     "schema": {"type": "array", "items": png}},
        "depth": {"title": "depth map", "schema": png},
    }
    return doc
