"""``/datasets``: describe, list, delete, and register files already under the shared root."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict, Field

from cpi_cl.errors import DatasetError
from cpi_cl.files.dataset_files import check_metadata, extension, kind_of
from cpi_cl.files.isolated import inspect_isolated

from .auth import Caller
from .problems import Problem, not_found
from .store import new_id, now
from .times import rfc3339
from .urls import base_url

router = APIRouter(tags=["datasets"])
Number = float | list[float]


class SharedDataset(BaseModel):
    """A file under the server's shared-storage root, registered without copying."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    path: Annotated[str, Field(min_length=1, max_length=4096,
                               description="relative to the shared root (or absolute inside it)")]
    kind: Literal["gamma", "frames"] | None = None
    pitch_a: Number | None = None
    pitch_b: Number | None = None
    offset_a: Number | None = None
    offset_b: Number | None = None
    pitch: float | None = None
    roi_a: list[int] | None = None
    roi_b: list[int] | None = None
    binning: int | None = None
    unit: Annotated[str, Field(max_length=32, description="length unit of the pitches when the "
                               "file does not say (um, mm, nm, cm, m)")] | None = None


def describe(d: dict, base: str) -> dict:
    info = d["info"]
    return {
        "id": d["id"], "kind": d["kind"], "filename": d["filename"], "source": d["source"],
        "bytes": d["bytes"], "sha256": d["sha256"], "created": rfc3339(d["created"]),
        **{k: v for k, v in info.items() if k not in ("kind",)},
        "links": [{"href": f"{base}/datasets/{d['id']}", "rel": "self"}],
    }


def _base(request: Request) -> str:
    return base_url(request)


Sha256 = Annotated[str | None, Query(
    pattern="^[0-9a-fA-F]{64}$",
    description="only the datasets whose file has this sha256 (64 hex digits): a client "
                "looks for a file it already uploaded before uploading it again")]


@router.get("/datasets", summary="List your datasets")
def list_datasets(request: Request, who: Caller, sha256: Sha256 = None) -> dict:
    store = request.app.state.store
    if sha256 is not None:
        rows = _with_sha256(store, None if who.admin else who.user, sha256.lower())
    else:
        rows = store.datasets(None if who.admin else who.user)
    return {"datasets": [describe(d, _base(request)) for d in rows]}


def _with_sha256(store, user: str | None, digest: str) -> list[dict]:
    """The datasets (of ``user``; all for None) whose file has sha256 ``digest``, newest first.
    Only uploads have one: the server computed it from the bytes it stored."""
    sql = "SELECT * FROM datasets WHERE sha256 = ?"
    args: tuple = (digest,)
    if user is not None:
        sql, args = sql + " AND user = ?", (digest, user)
    rows = store.all(sql + " ORDER BY created DESC LIMIT 100", args)
    for d in rows:
        d["info"] = json.loads(d["info"])
    return rows


@router.get("/datasets/{dataset_id}", summary="Describe a validated dataset")
def get_dataset(dataset_id: str, request: Request, who: Caller) -> dict:
    store = request.app.state.store
    d = store.dataset(dataset_id)
    if not who.owns(d):
        up = store.upload(dataset_id)
        if who.owns(up) and up["state"] == "uploading":
            raise Problem(404, "dataset-not-ready", f"upload {dataset_id} has {up['offset']} of "
                          f"{up['length']} bytes; the dataset exists once it completes")
        raise not_found("dataset", dataset_id)
    return describe(d, _base(request))


@router.delete("/datasets/{dataset_id}", status_code=204, summary="Delete a dataset")
def delete_dataset(dataset_id: str, request: Request,
                   who: Caller) -> Response:
    store = request.app.state.store
    d = store.dataset(dataset_id)
    if not who.owns(d):
        raise not_found("dataset", dataset_id)
    if store.delete_dataset(dataset_id) == "busy":
        raise Problem(409, "dataset-in-use", f"dataset {dataset_id} has accepted or running jobs")
    if d["source"] == "upload":
        shutil.rmtree(Path(d["path"]).parent, ignore_errors=True)
    return Response(status_code=204)


@router.post("/datasets", status_code=201, summary="Register a file under the shared root")
def register_shared(body: SharedDataset, request: Request,
                    who: Caller) -> Response:
    s = request.app.state.settings
    if s.shared_root is None:
        raise Problem(403, "shared-storage-disabled",
                      "this server has no shared-storage root (serve --shared-root DIR)")
    root = Path(s.shared_root).resolve()
    try:
        raw = Path(body.path)
        path = (raw if raw.is_absolute() else root / raw).resolve()
        inside = path.is_relative_to(root)
        is_file = inside and path.is_file()
    except (OSError, ValueError) as exc:  # too long, NUL bytes, loops...
        raise Problem(400, "not-a-file", f"unusable path: {exc}") from exc
    if not inside:
        raise Problem(403, "path-outside-shared-root",
                      f"{body.path!r} resolves outside the shared-storage root")
    if not is_file:
        raise Problem(400, "not-a-file", f"{body.path!r} is not a file under the shared root")
    meta = {k: ",".join(str(x) for x in v) if isinstance(v, list) else str(v)
            for k, v in body.model_dump(exclude={"path"}).items() if v is not None}
    try:
        ext = extension(path.name)
        kind = kind_of(ext, meta)
        info = inspect_isolated(path, ext, kind, check_metadata(ext, kind, meta),
                                max_data_bytes=s.max_dataset_bytes, limits=s.validator_limits)
    except DatasetError as exc:
        raise Problem(422, "invalid-dataset", f"{body.path}: {exc}") from exc
    d = {"id": new_id(), "user": who.user, "kind": kind, "filename": path.name,
         "path": str(path), "source": "shared", "bytes": path.stat().st_size, "sha256": None,
         "info": info, "created": now()}
    request.app.state.store.add_dataset(d)
    base = _base(request)
    return JSONResponse(describe(request.app.state.store.dataset(d["id"]), base), status_code=201,
                        headers={"Location": f"{base}/datasets/{d['id']}"})
