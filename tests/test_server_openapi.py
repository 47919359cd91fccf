"""The OpenAPI document says what the server does: schemathesis runs every check (tests/
schemathesis.toml names the documented 5xx and the 400s a schema cannot foresee) against a real
server with a token, a bounded number of examples per operation; and the document's security and
statuses, read directly."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from server_support import ServerThread

TOKEN = "openapi-test-token"
CONFIG = Path(__file__).parent / "schemathesis.toml"


@pytest.fixture(scope="module")
def server():
    s = ServerThread(auth_token=TOKEN, max_events=1100, max_windows=2, max_body_bytes=1 << 20)
    yield s
    s.stop()


@pytest.mark.slow
def test_schemathesis_all_checks_pass(server):
    st = Path(sys.executable).parent / "st"
    args = ["--config-file", str(CONFIG), "run", f"{server.url}/openapi.json", "--checks", "all"]
    args += ["--max-examples", "30", "--seed", "2", "--no-shrink", "--request-timeout", "20"]
    out = subprocess.run(
        [str(st), *args, "--header", f"Authorization: Bearer {TOKEN}"],
        capture_output=True,
        text=True,
        timeout=400,
    )
    assert out.returncode == 0, out.stdout[-6000:] + out.stderr[-2000:]
    assert "passed" in out.stdout


def test_the_token_is_asked_only_where_it_is_required(server):
    doc = httpx.get(f"{server.url}/openapi.json").json()
    secured = {
        (method, path) for path, ops in doc["paths"].items() for method, op in ops.items() if "security" in op
    }
    assert ("post", "/v1/poses") in secured and ("get", "/v1/model") in secured
    for open_path in ("/v2/health/live", "/v2/health/ready", "/v2/models/{model}/ready"):
        assert ("get", open_path) not in secured
        assert httpx.get(f"{server.url}{open_path.replace('{model}', 'pepnet')}").status_code == 200
    assert "security" not in doc  # no global requirement
    poses = doc["paths"]["/v1/poses"]["post"]["responses"]
    assert set(poses) == {"200", "400", "401", "408", "413", "415", "429", "503", "504"}
    assert not [op for ops in doc["paths"].values() for op in ops.values() if "422" in op["responses"]]
    window = doc["components"]["schemas"]["WindowJSON"]["properties"]
    assert (window["x"]["minItems"], window["x"]["maxItems"], window["x"]["items"]["maximum"]) == (
        1024,
        1100,
        239,
    )
