"""The optional parts of cpi-cl and the extra that installs each.

``pip install cpi-cl`` gives the library and the CLI. The HTTP service (``cpi-cl serve``,
``cpi-cl token``) needs ``cpi-cl[service]`` (FastAPI, uvicorn, prometheus-client); its client
(``cpi-cl submit``, ``cpi-cl live``, :mod:`cpi_cl.clients`) needs ``cpi-cl[client]`` (requests,
tuspy), and ``cpi-cl demo --service`` / ``--live`` both; cluster runs (``cpi-cl batch``,
``cpi-cl serve --dask``, :mod:`cpi_cl.distributed`) need ``cpi-cl[cluster]`` (Dask
distributed, dask-jobqueue); ``cpi-cl[all]`` installs all of them; ``cpi-cl[napari]`` adds
napari for the readers the package ships. :func:`require` turns a missing one into a message
that says what to install, before anything fails halfway.
"""

from __future__ import annotations

import importlib.util

from cpi_cl.errors import CPIError

#: extra -> (what it enables, the top-level modules it installs)
EXTRAS: dict[str, tuple[str, tuple[str, ...]]] = {
    "service": ("the HTTP service", ("fastapi", "uvicorn", "prometheus_client")),
    "client": ("the service's client", ("requests", "tusclient")),
    "cluster": ("running on a Dask cluster", ("dask", "distributed", "dask_jobqueue")),
}


class MissingExtraError(CPIError, ImportError):
    """An optional part of cpi-cl was used without its extra installed (a :class:`CPIError`
    for the CLI, an ImportError for ``import``)."""


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


def require(extra: str, modules: tuple[str, ...] | None = None) -> None:
    """Raise :class:`MissingExtraError` unless the modules of ``extra`` (or just ``modules``)
    can be imported; looks them up without importing them."""
    what, wanted = EXTRAS[extra]
    missing = [m for m in (wanted if modules is None else modules) if not _installed(m)]
    if missing:
        raise MissingExtraError(
            f"{what} needs the optional packages of cpi-cl[{extra}] ({', '.join(missing)} not "
            f"installed): pip install 'cpi-cl[{extra}]' (or 'cpi-cl[all]')")
