"""The pieces of the Dask path without a cluster: chunk tasks run in this process (the worker
plugin's process-wide fallback), shared-root checks, manifests and the completion sidecar."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from cpi_cl.distributed.chunks import assemble
from cpi_cl.distributed.manifest import is_complete, plan_batch, read_manifest
from cpi_cl.distributed.paths import PathOutsideRoot, inside
from cpi_cl.distributed.tasks import (
    ChunkSpec,
    chunk_name,
    chunk_ranges,
    done_path,
    refocus_chunk,
    write_output,
)
from cpi_cl.engines.opencl import OpenCLEngine
from cpi_cl.errors import CPIError
from cpi_cl.files.dataset import load_dataset
from cpi_cl.refocus import refocus_stack
from cpi_cl.volumes.outputs import write_stack
from cpi_cl.volumes.read import read_stack
from tests.distributed_fixtures import (
    MODEL,
    assert_same_stack,
    expected_plan,
    toml_manifest,
    write_datasets,
)

Z = [189.0, 191.5, 193.0, 195.0, 197.0, 199.0, 202.0]


def test_chunk_ranges_tile_the_plan() -> None:
    assert chunk_ranges(7, 3) == [(0, 3), (3, 6), (6, 7)]
    assert chunk_ranges(2, 8) == [(0, 2)]
    assert chunk_ranges(4, 0) == [(0, 1), (1, 2), (2, 3), (3, 4)]


def test_chunks_assemble_to_the_whole_stack(tmp_path, runtime) -> None:
    """Chunks of 3 planes refocused separately, assembled, equal one refocus of all planes,
    metadata included; a gap in the chunks is an error, not a shorter stack."""
    (path,) = write_datasets(tmp_path, [16])
    plan = expected_plan(Z)
    specs = [ChunkSpec(str(path), plan, a, b, str(tmp_path / chunk_name(a, b)), (str(tmp_path),))
             for a, b in chunk_ranges(len(Z), 3)]
    results = [refocus_chunk(s) for s in reversed(specs)]  # order must not matter
    assert [r["planes"] for r in results] == [1, 3, 3]
    got = assemble([r["chunk"] for r in results], len(Z))
    want = refocus_stack(load_dataset(path), plan, OpenCLEngine(runtime))
    assert_same_stack(got, want)
    assert got.meta == want.meta
    assert [p.coefficients for p in got.planes] == [p.coefficients for p in want.planes]
    with pytest.raises(CPIError, match="do not tile"):
        assemble([results[0]["chunk"], results[2]["chunk"]], len(Z))
    # a rerun of a chunk whose file exists reuses it
    again = refocus_chunk(specs[0])
    assert again["reused"] is True


def test_write_output_records_hashes_and_verifies(tmp_path, runtime) -> None:
    (path,) = write_datasets(tmp_path, [16])
    plan = expected_plan(Z)
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    specs = [ChunkSpec(str(path), plan, a, b, str(scratch / chunk_name(a, b)), (str(tmp_path),))
             for a, b in chunk_ranges(len(Z), 4)]
    out = tmp_path / "scan.exr"
    res = write_output([refocus_chunk(s) for s in specs], str(out), [str(tmp_path)], len(Z),
                       {"inputs_sha256": "abc"}, str(scratch))
    assert not scratch.exists()
    side = json.loads(done_path(out).read_text())
    assert side["output_sha256"] == res["output_sha256"]
    assert is_complete(out, "abc") == (True, "complete")
    assert is_complete(out, "other")[0] is False
    want = refocus_stack(load_dataset(path), plan, OpenCLEngine(runtime))
    ref = write_stack(tmp_path / "want.exr", want)
    assert_same_stack(read_stack(out), read_stack(ref))
    with open(out, "r+b") as fh:  # a changed output is no longer complete
        fh.seek(-4, os.SEEK_END)
        fh.write(b"\0\0\0\1")
    assert is_complete(out, "abc") == (False, "output changed since it was written")


def test_paths_outside_the_shared_root_are_refused(tmp_path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    (outside,) = write_datasets(tmp_path, [16])
    (root / "link.npz").symlink_to(outside)
    with pytest.raises(PathOutsideRoot):
        inside("../scan0.npz", [root])
    with pytest.raises(PathOutsideRoot):
        inside("link.npz", [root])  # a symbolic link that leaves the root
    assert inside("sub/x.npz", [root]) == root / "sub" / "x.npz"
    spec = ChunkSpec(str(outside), expected_plan(Z), 0, 2, str(root / "c.npz"), (str(root),))
    with pytest.raises(PathOutsideRoot):
        refocus_chunk(spec)
    assert not (root / "c.npz").exists()


def test_manifest_toml_and_yaml_mean_the_same(tmp_path) -> None:
    write_datasets(tmp_path, [16, 16])
    jobs = [{"dataset": "scan0.npz", "output": "a.exr"},
            {"dataset": "scan1.npz", "output": "b.h5", "z": [193.0, 199.0], "aperture": 40.0}]
    defaults = {"optics": MODEL, "z": Z, "aperture": 50.0, "flip_b": "y"}
    toml_manifest(tmp_path / "m.toml", jobs, defaults)
    import yaml

    (tmp_path / "m.yaml").write_text(yaml.safe_dump({"defaults": defaults, "jobs": jobs}))
    a = plan_batch(read_manifest(tmp_path / "m.toml"))
    b = plan_batch(read_manifest(tmp_path / "m.yaml"))
    assert [j.inputs for j in a] == [j.inputs for j in b]
    assert [j.inputs_sha256 for j in a] == [j.inputs_sha256 for j in b]
    assert a[0].plan == expected_plan(Z)
    assert a[1].plan == expected_plan([193.0, 199.0], aperture=40.0)
    assert a[0].inputs_sha256 != a[1].inputs_sha256


@pytest.mark.parametrize("job, message", [
    ({"dataset": "scan0.npz", "output": "a.exr", "optics": MODEL, "zz": [1.0]}, "zz"),
    ({"dataset": "scan0.npz", "output": "a.exr", "optics": {"model": "clm", "f": 1.0}}, "ma"),
    ({"dataset": "scan0.npz", "output": "a.png", "optics": MODEL, "z": Z}, "output format"),
    ({"dataset": "nope.npz", "output": "a.exr", "optics": MODEL, "z": Z}, "not found"),
    ({"dataset": "../x.npz", "output": "a.exr", "optics": MODEL, "z": Z}, "outside"),
    ({"dataset": "scan0.npz", "output": "a.ome.zarr", "optics": MODEL, "z": [190.0, 191.0, 195.0]},
     "regular cube"),
    ({"output": "a.exr", "optics": MODEL, "z": Z}, "'dataset'"),
])
def test_bad_manifest_jobs_are_refused_before_any_work(tmp_path, job, message) -> None:
    write_datasets(tmp_path, [16])
    toml_manifest(tmp_path / "m.toml", [job])
    with pytest.raises(CPIError, match=message) as info:
        plan_batch(read_manifest(tmp_path / "m.toml"))
    assert "job 1" in str(info.value)


def test_existing_unverified_output_needs_overwrite(tmp_path) -> None:
    write_datasets(tmp_path, [16])
    toml_manifest(tmp_path / "m.toml", [{"dataset": "scan0.npz", "output": "a.npz",
                                         "optics": MODEL, "z": Z}])
    (tmp_path / "a.npz").write_bytes(b"not ours")
    with pytest.raises(FileExistsError, match="--overwrite"):
        plan_batch(read_manifest(tmp_path / "m.toml"))
    (job,) = plan_batch(read_manifest(tmp_path / "m.toml"), overwrite=True)
    assert job.status == "pending"
    assert np.isfinite(len(job.plan.planes))
