"""The optional extras: without ``cpi-cl[service]``, ``cpi-cl[client]`` or ``cpi-cl[cluster]``
the library, the CLI and its help still work, and the commands that need one say which to
install.

Each case runs in a child process whose import system refuses the extra's packages (a
``sys.meta_path`` finder that raises ModuleNotFoundError for them, as a missing package does),
so nothing is uninstalled.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SERVICE = ("fastapi", "uvicorn", "prometheus_client")
CLUSTER = ("dask", "distributed", "dask_jobqueue")
CLIENT = ("requests", "tusclient")
BLOCKED_FOR = {"service": SERVICE, "client": CLIENT, "cluster": CLUSTER}

BLOCK = """
import sys
BLOCKED = set(sys.argv[1].split(","))

class _Missing:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r}", name=name)
        return None

sys.meta_path.insert(0, _Missing())
del sys.argv[1]
"""


def _run(blocked: tuple[str, ...], code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", BLOCK + code, ",".join(blocked)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


def _cli(blocked: tuple[str, ...], *argv: str) -> subprocess.CompletedProcess:
    return _run(blocked, f"from cpi_cl.cli.main import main\nsys.exit(main({list(argv)!r}))")


def test_the_library_and_the_help_need_no_extra():
    """Planning, request validation, dataset-file checks, result writing and every command's
    help import without FastAPI, uvicorn, requests, tuspy or Dask."""
    everything = SERVICE + CLUSTER + CLIENT
    r = _run(everything, (
        "import json\n"
        "import cpi_cl.refocus, cpi_cl.request.requests, cpi_cl.files.dataset_files\n"
        "import cpi_cl.volumes.results, cpi_cl.request.schema\n"
        "from cpi_cl.cli.main import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"))
    assert r.returncode == 0, r.stderr
    loaded = set(json.loads(r.stdout.strip().splitlines()[-1]))
    assert not loaded & set(everything), loaded & set(everything)


@pytest.mark.parametrize("argv,extra", [
    (("serve", "--no-auth", "--port", "0"), "service"),
    (("token", "create", "--user", "u"), "service"),
    (("demo", "--service"), "service"),
    (("demo", "--live"), "client"),
    (("submit", "missing.npz", "-o", "s.npz"), "client"),
    (("live", "--follow", "."), "client"),
    (("batch", "missing.toml"), "cluster"),
], ids=["serve", "token", "demo-service", "demo-live", "submit", "live", "batch"])
def test_a_command_without_its_extra_names_it(tmp_path, argv, extra):
    blocked = BLOCKED_FOR[extra]
    argv = (*argv, "--data-dir", str(tmp_path)) if argv[0] in ("serve", "token") else argv
    if argv[0] == "demo":
        argv = (*argv, "--out", str(tmp_path / "demo"))
    r = _cli(blocked, *argv)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert f"pip install 'cpi-cl[{extra}]'" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]


@pytest.mark.parametrize("module,extra", [("cpi_cl.distributed.manifest", "cluster"),
                                          ("cpi_cl.clients.client", "client")])
def test_importing_a_package_without_its_extra_is_an_import_error_naming_it(module, extra):
    r = _run(BLOCKED_FOR[extra], f"try:\n    import {module}\n"
                                 "except ImportError as exc:\n    print('ERR', exc)\n")
    assert r.returncode == 0, r.stderr
    assert "ERR" in r.stdout and f"pip install 'cpi-cl[{extra}]'" in r.stdout, r.stdout
