"""Batch manifests (TOML or YAML) and the plan of a batch: which outputs to make, which are
already complete.

A manifest is a list of jobs (``[[job]]`` in TOML, ``jobs:`` in YAML), each with ``dataset``,
``output`` (its extension picks the format) and the refocus inputs of the service (one
:class:`cpi_cl.request.requests.RefocusRequest`,
:meth:`~cpi_cl.request.requests.RefocusRequest.from_manifest`:
``optics``, ``z`` or ``z_range``, ``transform``, ``aperture``, ``p``, ``flip_a``, ``flip_b``,
``setup``, ``correction``, ``interpolation``, ``grid_origin``, ``unit``), which mean what the
``cpi-cl refocus`` flags mean (a job without ``setup``, ``flip_a`` and ``flip_b`` takes the
dataset's recorded setup, and then may leave ``optics`` out); ``unit`` overrides the
dataset's length unit in the output (``cpi-cl batch --unit`` gives it to every job that names
none). An optional ``[defaults]`` table is
merged into every job and an optional ``[slurm]`` table configures ``--slurm``
(:mod:`cpi_cl.distributed.slurm`). Relative paths are relative to the manifest's folder.
``[batch.worker_paths]`` (``"client folder" = "workers' folder"``) names where the workers
mount folders that they do not see at the client's path
(:class:`~cpi_cl.distributed.paths.WorkerPaths`).

An output is *complete* when its sidecar ``OUTPUT.cpi-done.json`` records the sha256 of the
output as it is now and the sha256 of the inputs (dataset file bytes + parameters) as they are now.
"""

from __future__ import annotations

import hashlib
import json
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from cpi_cl.distributed.paths import (
    PathOutsideRoot,
    WorkerPaths,
    as_roots,
    file_sha256,
    inside,
    tree_sha256,
)
from cpi_cl.distributed.tasks import DONE_FORMAT, done_path
from cpi_cl.errors import CPIError
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.request.requests import MANIFEST_FIELDS, RefocusRequest
from cpi_cl.volumes.formats import CUBE_SUFFIXES
from cpi_cl.volumes.outputs import output_format

JOB_FIELDS = MANIFEST_FIELDS
#: formats that resample the stack onto one regular cube (need equally spaced z)
CUBE_FORMATS = CUBE_SUFFIXES
TOP_LEVEL = ("job", "jobs", "defaults", "slurm", "batch")


@dataclass
class Manifest:
    """A parsed manifest: raw job tables (defaults merged), the ``[slurm]`` and ``[batch]``
    tables, and the folder relative paths start from."""

    path: Path
    jobs: list[dict]
    slurm: dict = field(default_factory=dict)
    batch: dict = field(default_factory=dict)
    #: ``[batch.worker_paths]``: where the workers see the client's folders
    worker_paths: WorkerPaths = field(default_factory=WorkerPaths)

    @property
    def folder(self) -> Path:
        return self.path.resolve().parent


def read_manifest(path: str | os.PathLike) -> Manifest:
    """Parse a ``.toml`` or ``.yaml``/``.yml`` manifest (CPIError naming the problem)."""
    p = Path(path)
    if not p.is_file():
        raise CPIError(f"manifest not found: {p}")
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            with open(p, "rb") as fh:
                doc = tomllib.load(fh)
        elif suffix in (".yaml", ".yml"):
            import yaml

            with open(p, encoding="utf-8") as fh:
                doc = yaml.safe_load(fh)
        else:
            raise CPIError(f"manifest {p.name}: use a .toml, .yaml or .yml file")
    except CPIError:
        raise
    except Exception as exc:  # tomllib.TOMLDecodeError, yaml.YAMLError, UnicodeDecodeError
        raise CPIError(f"cannot parse manifest {p}: {exc}") from exc
    if not isinstance(doc, dict):
        raise CPIError(f"manifest {p}: expected a table with a list of jobs")
    unknown = sorted(set(doc) - set(TOP_LEVEL))
    if unknown:
        raise CPIError(f"manifest {p}: unknown top-level keys {unknown} (use {list(TOP_LEVEL)})")
    jobs = doc.get("job", doc.get("jobs"))
    if "job" in doc and "jobs" in doc:
        raise CPIError(f"manifest {p}: give either 'job' or 'jobs', not both")
    if not isinstance(jobs, list) or not jobs:
        raise CPIError(f"manifest {p}: no jobs (add [[job]] tables, or a 'jobs:' list in YAML)")
    defaults = doc.get("defaults") or {}
    for name in ("defaults", "slurm", "batch"):
        if not isinstance(doc.get(name) or {}, dict):
            raise CPIError(f"manifest {p}: '{name}' must be a table")
    merged = []
    for k, job in enumerate(jobs):
        if not isinstance(job, dict):
            raise CPIError(f"manifest {p}: job {k + 1} is not a table")
        merged.append({**defaults, **job})
    batch = dict(doc.get("batch") or {})
    worker_paths = WorkerPaths.parse(batch.get("worker_paths"), p.resolve().parent,
                                     f"manifest {p}: [batch] worker_paths")
    return Manifest(p, merged, dict(doc.get("slurm") or {}), batch, worker_paths)


@dataclass
class BatchJob:
    """One output of a batch, planned: ``status`` is ``pending`` or ``skipped`` (complete)."""

    index: int
    name: str
    dataset: Path
    output: Path
    inputs: dict
    plan: RefocusPlan
    dataset_sha256: str
    inputs_sha256: str
    status: str = "pending"
    note: str = ""
    #: the request's override of the dataset's length unit (None: the dataset's own)
    unit: str | None = None
    #: where the workers see ``dataset``, ``output`` and the roots (the manifest's mapping)
    worker_paths: WorkerPaths = field(default_factory=WorkerPaths)

    @property
    def planes(self) -> int:
        return len(self.plan.planes)

    def record(self) -> dict:
        """What the sidecar records besides the output's hash."""
        return {"dataset": str(self.dataset), "dataset_sha256": self.dataset_sha256,
                "inputs_sha256": self.inputs_sha256, "parameters": self.inputs}


def inputs_sha256(dataset_sha256: str, inputs: dict) -> str:
    """SHA-256 of the dataset file's hash and the canonical JSON of the parameters."""
    doc = json.dumps({"dataset_sha256": dataset_sha256, "parameters": inputs}, sort_keys=True)
    return hashlib.sha256(doc.encode()).hexdigest()


def is_complete(output: Path, expected_inputs_sha256: str) -> tuple[bool, str]:
    """``(complete, why not)``: the sidecar matches the inputs and the output's bytes."""
    side = done_path(output)
    if not side.is_file():
        return False, "no sidecar"
    try:
        doc = json.loads(side.read_text())
    except (OSError, ValueError) as exc:
        return False, f"unreadable sidecar: {exc}"
    if not isinstance(doc, dict) or doc.get("format") != DONE_FORMAT:
        return False, "sidecar of another format"
    if doc.get("inputs_sha256") != expected_inputs_sha256:
        return False, "inputs or parameters changed"
    if not output.exists():
        return False, "output missing"
    if tree_sha256(output) != doc.get("output_sha256"):
        return False, "output changed since it was written"
    return True, "complete"


def _check_cube(plan: RefocusPlan, out: Path) -> None:
    """Refuse before any work a plan that the cube formats cannot store."""
    import numpy as np

    from cpi_cl.volumes.grid import regular_z

    zs = [p.z for p in plan.planes]
    if any(z is None for z in zs):
        raise CPIError(f"{out.name} needs the z of every plane (explicit alpha/beta "
                       "give none); write .exr, .h5 or .npz")
    regular_z(np.sort(np.asarray(zs, dtype=np.float64)), out.name)


def plan_batch(manifest: Manifest, roots=None, *, overwrite: bool = False,
               verify: bool = True) -> list[BatchJob]:
    """Validate every job and decide what runs: a complete output is ``skipped``; an existing
    output that is not complete is an error unless ``overwrite``. ``roots`` default to the
    manifest's folder. ``verify=False`` skips hashing (dry runs of huge batches)."""
    rs = as_roots(roots if roots is not None else manifest.folder)
    jobs: list[BatchJob] = []
    seen: dict[Path, int] = {}
    for k, raw in enumerate(manifest.jobs):
        where = f"job {k + 1}" + (f" ({raw['name']})" if raw.get("name") else "")
        try:
            job = _plan_job(k, raw, where, manifest, rs, seen, verify)
            job.worker_paths = manifest.worker_paths
        except CPIError as exc:
            if str(exc).startswith(where):
                raise
            cls = PathOutsideRoot if isinstance(exc, PathOutsideRoot) else CPIError
            raise cls(f"{where}: {exc}") from None
        if job.status != "skipped" and job.output.exists() and verify and not overwrite:
            raise FileExistsError(f"{where}: {job.output} exists but is not a verified output "
                                  f"of these inputs ({job.note[11:]}); use --overwrite to "
                                  "replace it")
        jobs.append(job)
    return jobs


def _plan_job(k: int, raw: dict, where: str, manifest: Manifest, rs: tuple[Path, ...],
              seen: dict[Path, int], verify: bool) -> BatchJob:
    from cpi_cl.files.dataset_files import (
        extension,
        header_dataset,
        info_setup,
        inspect,
        kind_of,
    )

    for key in ("dataset", "output"):
        if not isinstance(raw.get(key), str) or not raw.get(key):
            raise CPIError(f"{where}: '{key}' (a path) is required")
    ds_path = inside(raw["dataset"], rs, base=manifest.folder)
    out = inside(raw["output"], rs, base=manifest.folder)
    fmt = output_format(out)
    if not out.parent.is_dir():
        raise CPIError(f"output folder does not exist: {out.parent}")
    if out in seen:
        raise CPIError(f"output {out} is also the output of job {seen[out] + 1}")
    seen[out] = k
    if not ds_path.is_file():
        raise CPIError(f"dataset not found: {ds_path}")
    ext = extension(ds_path.name)
    info = inspect(ds_path, ext, kind_of(ext, {}), {})
    if info["kind"] != "gamma":
        raise CPIError("batch refocuses correlation datasets (gamma), not frames")
    # a job that gives no setup and no flip takes the dataset's recorded setup
    request = RefocusRequest.from_manifest(raw, where, info_setup(info))
    inputs = request.parameters()
    plan = request.to_plan(header_dataset(info))  # built once: the chunks get this plan
    if fmt in CUBE_FORMATS:
        _check_cube(plan, out)
    ds_sha = file_sha256(ds_path) if verify else ""
    job = BatchJob(k, raw.get("name") or ds_path.stem, ds_path, out, inputs, plan, ds_sha,
                   inputs_sha256(ds_sha, inputs), unit=request.unit)
    if verify:
        done, why = is_complete(out, job.inputs_sha256)
        if done:
            job.status, job.note = "skipped", "already complete (hash verified)"
        elif out.exists():
            job.note = f"replacing: {why}"
    return job
