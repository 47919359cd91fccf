"""The TypeScript SDK (clients/typescript, built by `make clients-setup`): `node --test` runs its
vector tests and, against a real server on loopback started here, its PoseClient tests, which
compare its poses with onnxruntime's on the same windows."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from server_support import N, ServerThread, direct, tiny_model

from pepnet.events import cut_windows

PACKAGE = Path(__file__).resolve().parent.parent / "clients" / "typescript"
VECTORS = PACKAGE.parent / "vectors" / "windows.json"
NODE = shutil.which("node")

pytestmark = pytest.mark.skipif(
    NODE is None or not (PACKAGE / "dist" / "test").is_dir(),
    reason="node or the built TypeScript SDK is missing (run `make clients-setup`)",
)


def test_typescript_sdk_against_a_real_server(tmp_path):
    case = next(c for c in json.loads(VECTORS.read_text())["cases"] if c["name"] == "ijrr-1024")
    assert case["n"] == N
    events = {k: np.asarray(v) for k, v in case["events"].items()}
    windows = [{k: v[a:b] for k, v in events.items()} for a, b in cut_windows(len(events["t"]), N)]
    expected = tmp_path / "expected.json"
    expected.write_text(json.dumps(direct(windows).tolist()))
    server = ServerThread(max_windows=8)
    try:
        env = {
            **os.environ,
            "PEPNET_TEST_SERVER": server.url,
            "PEPNET_TEST_GRPC": server.target,
            "PEPNET_TEST_EXPECTED": str(expected),
            "PEPNET_TEST_MODEL": str(tiny_model()),
        }
        run = subprocess.run(
            [NODE, "--test", *map(str, sorted((PACKAGE / "dist" / "test").glob("*.test.js")))],
            cwd=PACKAGE,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
        )
    finally:
        server.stop()
    report = run.stdout + run.stderr
    assert run.returncode == 0, report[-4000:]
    assert "# fail 0" in report and "# skipped 0" in report, report[-4000:]
