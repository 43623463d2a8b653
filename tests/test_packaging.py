"""The wheel holds one namespace, ``cpi_cl``, with the kernels and the service inside it, and
what it installs runs outside the source tree."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_is_one_namespace_that_runs_outside_the_checkout(tmp_path):
    wheel_dir = tmp_path / "wheel"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(wheel_dir), str(ROOT)], check=True, timeout=300)
    wheel = next(wheel_dir.glob("cpi_cl-*.whl"))
    names = set(zipfile.ZipFile(wheel).namelist())
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith(".dist-info")}
    assert tops == {"cpi_cl"}, tops
    # every source file of the checkout, under the name the wheel gives it
    expected = {f"cpi_cl/kernels/{p.name}" for p in (ROOT / "kernels").glob("*.cl")}
    expected |= {p.relative_to(ROOT).as_posix() for p in (ROOT / "cpi_cl").rglob("*.py")}
    expected |= {"cpi_cl/server/" + p.relative_to(ROOT / "server").as_posix()
                 for p in (ROOT / "server").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts}
    assert not expected - names, sorted(expected - names)

    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target",
                    str(target), str(wheel)], check=True, timeout=300)
    code = ("import cpi_cl.server.app, cpi_cl.server.app as a\n"
            "from cpi_cl.opencl.kernel_files import kernel_dir\n"
            "print(kernel_dir()); print(a.STATIC); print(cpi_cl.server.__file__)")
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(target)},
    ).stdout.split()
    assert [Path(p) for p in out] == [target / "cpi_cl" / "kernels",
                                      target / "cpi_cl" / "server" / "static",
                                      target / "cpi_cl" / "server" / "__init__.py"]
    assert (target / "cpi_cl" / "server" / "static" / "index.html").is_file()
