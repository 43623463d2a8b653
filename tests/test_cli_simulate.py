"""``cpi-cl simulate`` with an incomplete optics description, through the real command line:
a usage error (exit 2, one line naming what is missing), never a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCENE = ["--layer", "195:slits", "--shape-a", "8", "--shape-b", "8", "--pitch-a", "0.2",
         "--pitch-b", "0.2"]


def simulate(out, *flags: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "cpi_cl.cli.main", "simulate", "-o", str(out),
                           *SCENE, *flags], capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(("flags", "says"), [
    ((), "simulate needs an optics model: --optics arbitrary-planes --f F --za ZA --zb ZB, "
         "or --optics clm --f F --ma MA --mb MB"),
    (("--optics", "explicit"), "simulate needs an optics model"),
    (("--f", "100"), "--optics arbitrary-planes needs --za --zb"),
    (("--optics", "clm", "--f", "30", "--ma", "4.2"), "--optics clm needs --mb"),
    (("--f", "100", "--za", "210", "--zb", "190", "--aperture", "50", "--p1", "1"),
     "--p1 and --p2 go together"),
])
def test_incomplete_optics_is_a_usage_error(tmp_path, flags, says):
    out = tmp_path / "sim.npz"
    r = simulate(out, *flags)
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("cpi-cl: error: ") and says in line, r.stderr
    assert not out.exists()


def test_a_complete_setup_still_simulates(tmp_path):
    out = tmp_path / "sim.npz"
    r = simulate(out, "--f", "100", "--za", "210", "--zb", "190", "--aperture", "50",
                 "--flip-b", "y")
    assert r.returncode == 0, r.stderr
    assert out.exists()
