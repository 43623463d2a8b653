"""The cpi-cl HTTP service: tus uploads, OGC API - Processes jobs, results, a durable SQLite
queue with worker processes, bearer-token auth and a web page (see docs/service.md).

Modules: :mod:`.app` (the FastAPI app), :mod:`.store` (SQLite: leases, fencing),
:mod:`.tus` (uploads), :mod:`.datasets` / :mod:`.routes_datasets` (validation, shared root),
:mod:`.processes` / :mod:`.jobs` (OGC), :mod:`.worker` / :mod:`.executor` (execution),
:mod:`.artifacts` (result files), :mod:`.auth`, :mod:`.problems`, :mod:`.metrics`, :mod:`.ops`,
:mod:`.logs`, :mod:`.config`, :mod:`.embedded` (the demo through the service).
"""
