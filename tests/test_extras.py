"""The optional extras: without ``cpi-cl[service]`` or ``cpi-cl[cluster]`` the library, the CLI
and its help still work, and the commands that need one say which to install.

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
    """Planning, request validation, dataset-file checks, result writing, the client and every
    command's help import without FastAPI, uvicorn or Dask."""
    r = _run(SERVICE + CLUSTER, (
        "import json\n"
        "import cpi_cl.refocus, cpi_cl.request.requests, cpi_cl.files.dataset_files\n"
        "import cpi_cl.volumes.results\n"
        "import cpi_cl.clients.client, cpi_cl.request.schema\n"
        "from cpi_cl.cli.main import main\n"
        "try:\n    main(['--help'])\nexcept SystemExit as e:\n    assert e.code == 0\n"
        "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))\n"))
    assert r.returncode == 0, r.stderr
    loaded = set(json.loads(r.stdout.strip().splitlines()[-1]))
    assert not loaded & set(SERVICE + CLUSTER), loaded & set(SERVICE + CLUSTER)


@pytest.mark.parametrize("argv,extra", [
    (("serve", "--no-auth", "--port", "0"), "service"),
    (("token", "create", "--user", "u"), "service"),
    (("demo", "--service"), "service"),
    (("batch", "missing.toml"), "cluster"),
], ids=["serve", "token", "demo-service", "batch"])
def test_a_command_without_its_extra_names_it(tmp_path, argv, extra):
    blocked = SERVICE if extra == "service" else CLUSTER
    argv = (*argv, "--data-dir", str(tmp_path)) if argv[0] in ("serve", "token") else argv
    if argv[0] == "demo":
        argv = (*argv, "--out", str(tmp_path / "demo"))
    r = _cli(blocked, *argv)
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert f"pip install 'cpi-cl[{extra}]'" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]


def test_importing_the_cluster_package_without_dask_is_an_import_error_naming_the_extra():
    r = _run(CLUSTER, "try:\n    import cpi_cl.distributed.manifest\n"
                      "except ImportError as exc:\n    print('ERR', exc)\n")
    assert r.returncode == 0, r.stderr
    assert "ERR" in r.stdout and "pip install 'cpi-cl[cluster]'" in r.stdout, r.stdout
