"""The cpi-cl HTTP service: tus uploads, OGC API - Processes jobs, results, a durable SQLite
queue with worker processes, bearer-token auth and a web page (see docs/service.md).

Modules: :mod:`.app` (the FastAPI app), :mod:`.store` (SQLite: leases, fencing),
:mod:`.tus` (uploads), :mod:`.routes_datasets` (registration, shared root),
:mod:`.processes` / :mod:`.jobs` (OGC), :mod:`.worker` / :mod:`.executor` (execution),
:mod:`.artifacts` (result headers), :mod:`.auth`, :mod:`.problems`, :mod:`.metrics`, :mod:`.ops`,
:mod:`.logs`, :mod:`.config`.

The checkout keeps it in the top-level ``server/`` folder; installed, it is
``cpi_cl.server`` (one namespace), and it needs the ``service`` extra.

May import every part of the library (cpi_cl.* below the CLI) and never cpi_cl.cli; no part
of the library imports it (tests/test_layers.py checks both). Dataset-file validation is
:mod:`cpi_cl.files.dataset_files`, result files :mod:`cpi_cl.volumes.results`, the job inputs and
their plan :mod:`cpi_cl.request.requests` (schema :mod:`cpi_cl.request.schema`), the output
formats :mod:`cpi_cl.volumes.formats`.
"""
