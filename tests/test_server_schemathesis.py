"""``schemathesis`` against the running server's /openapi.json finds no 5xx answer.

This module is also the run's hooks module (``SCHEMATHESIS_HOOKS``): it teaches schemathesis
to send tus ``application/offset+octet-stream`` bodies."""

from __future__ import annotations

import os
import subprocess
import sys

import schemathesis

from tests.server_fixtures import ROOT, Server, dataset_file, make_token


@schemathesis.serializer("application/offset+octet-stream")
def _octets(ctx, value) -> bytes:
    if isinstance(value, bytes | bytearray):
        return bytes(value)
    return str(value).encode()


def test_schemathesis_finds_no_server_errors(tmp_path):
    data = tmp_path / "data"
    tok = make_token(data, "fuzz", admin=True)
    with Server(data, "--shared-root", str(tmp_path), workers=0) as srv:
        from cpi_cl.clients.client import Client

        Client(srv.url, tok).upload(dataset_file(tmp_path, 8)[0], resume=False)
        r = subprocess.run(
            [sys.executable, "-m", "schemathesis.cli", "run", f"{srv.url}/openapi.json",
             "--checks", "not_a_server_error", "--max-examples", "15", "--no-color",
             "--request-timeout", "20", "--seed", "1", "-H", f"Authorization: Bearer {tok}"],
            cwd=ROOT, capture_output=True, text=True, timeout=240,
            env={**os.environ, "SCHEMATHESIS_HOOKS": "tests.test_server_schemathesis"})
        print(r.stdout[-4000:])
        assert r.returncode == 0, r.stdout[-6000:] + r.stderr[-2000:]
        assert "passed" in r.stdout
        assert '"status": 500' not in srv.log.read_text()
