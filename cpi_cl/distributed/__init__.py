"""Cluster reconstructions on Dask distributed: a worker plugin holding one OpenCL engine per
worker, chunk tasks that read and write shared storage, batch manifests, SLURM (dask-jobqueue).

See ``docs/cluster.md``. Modules: :mod:`~cpi_cl.distributed.plugin` (the worker plugin),
:mod:`~cpi_cl.distributed.tasks` (the tasks), :mod:`~cpi_cl.distributed.chunks` (chunk files),
:mod:`~cpi_cl.distributed.manifest` (manifests, resumption), :mod:`~cpi_cl.distributed.batch`
(running a batch), :mod:`~cpi_cl.distributed.slabs` (one dataset in slabs across workers),
:mod:`~cpi_cl.distributed.tiles` (one correlation in tiles x frame ranges),
:mod:`~cpi_cl.distributed.slurm` (``SLURMCluster`` configuration).

May import: every part of the library below the CLI (never :mod:`cpi_cl.server`).
"""

from cpi_cl.extras import require

require("cluster", ("dask", "distributed"))  # a message naming the extra if Dask is missing

from cpi_cl.distributed.plugin import PLUGIN_NAME, OpenCLPlugin  # noqa: E402 (after the check)

__all__ = ["PLUGIN_NAME", "OpenCLPlugin"]
