"""Refocus a dataset into a stack: the one entry point shared by the CLI, service and batch."""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from cpi_cl import __version__
from cpi_cl.engines import ENGINES, make_engine
from cpi_cl.files.dataset import Dataset
from cpi_cl.model.optics import RefocusPlan
from cpi_cl.model.planes import plan_layouts
from cpi_cl.volumes.stack import Plane, Stack

__all__ = ["ENGINES", "make_engine", "refocus_stack"]  # the factory: cpi_cl.engines


def refocus_stack(
    ds: Dataset,
    plan: RefocusPlan,
    engine="opencl",
    progress: Callable[[int, int], None] | None = None,
) -> Stack:
    """Refocus every plane of ``plan``. ``engine`` is a name or an engine object.

    ``progress(done, total)`` is called after each plane; an exception raised from it stops the
    run (used for cancellation).
    The stack's lengths (x, y, z, pitches) are in the dataset's unit, recorded as
    ``meta["unit"]`` (``unknown`` when the dataset does not say).
    """
    eng = make_engine(engine) if isinstance(engine, str) else engine
    layouts = plan_layouts(ds, plan)
    total = len(layouts)
    # provenance hash (once per Dataset) in a side thread: hashlib releases the GIL, so it
    # overlaps the device work; a cancelled run does not wait for it
    report = None if progress is None else lambda k: progress(k, total)
    if ds.is_lazy and hasattr(eng, "prepare"):
        # a Gamma on disk: hashed from the slabs the refocus reads (one read of the file for
        # both) when that pass reads every row once, in order; else one more pass
        op = eng.prepare(ds, plan, layouts)
        images = op.apply(ds.gamma, report, sha256=True)
        dataset_sha256 = getattr(op, "last_sha256", None) or ds.sha256
    else:
        pool = ThreadPoolExecutor(max_workers=1)
        try:
            sha = pool.submit(lambda: ds.sha256)
            images = eng.refocus(ds, plan, layouts, report)
            dataset_sha256 = sha.result()
        finally:
            pool.shutdown(wait=False)
    return stack_of(ds, plan, layouts, images, eng, dataset_sha256)


def stack_of(ds: Dataset, plan: RefocusPlan, layouts, images, eng, dataset_sha256: str | None,
             info: dict | None = None) -> Stack:
    """The stack of ``images`` (one per plane layout of ``layouts``, in order: ``[y, x]``, or
    ``[x]`` for a 2D Gamma) refocused by ``eng`` with ``plan``: each plane's z, coefficients
    and output grids (in the dataset's length unit), and the provenance ``meta`` (the dataset's
    unit and digest, the engine and its device, the plan's options, then ``info``)."""
    planes = []
    for lay, img in zip(layouts, images, strict=True):
        coeffs = {"x": vars(lay.spec.x).copy()}
        if lay.spec.y is not None:
            coeffs["y"] = vars(lay.spec.y).copy()
        planes.append(
            Plane(
                z=lay.spec.z,
                alpha=lay.spec.x.alpha,
                beta=lay.spec.x.beta,
                image=np.asarray(img),  # float32 from opencl, float64 from reference
                x=lay.gx.x,
                y=None if lay.gy is None else lay.gy.x,
                coefficients=coeffs,
            )
        )
    meta = {
        "software": f"cpi-cl {__version__}",
        # the dataset's length unit (cpi_cl.model.units), or "unknown": every writer labels with it
        "unit": ds.unit,
        "dataset_sha256": dataset_sha256,
        "engine": eng.name,
        "device": eng.device_description(),
        # why this device (PYOPENCL_CTX or the ranking of cpi_cl.opencl.runtime)
        "device_choice": getattr(eng, "device_choice", lambda: "host CPU (no OpenCL)")(),
        "correction": plan.correction,
        "interpolation": plan.interpolation,
        "grid_origin": plan.grid_origin,
        "aperture_radius": None if plan.aperture is None else plan.aperture.radius,
        **{f"optics_{k}": v for k, v in plan.meta.items()},
        **(info or {}),
    }
    return Stack(planes, meta)
