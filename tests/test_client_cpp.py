"""The C++ SDK (clients/cpp, built by `make clients-cpp`, whose ctest runs the vector, check and reader
tests and builds the docs' example against an installed copy) against real servers started here: its
gtest suite against a ServerThread (onnxruntime's poses on the same windows), the example programs
streaming a fixture file (the poses the Python SDK gets), and its session through SIGTERM and SIGKILL
of the servers mid-stream of 300 windows (the choreography of tests/test_client_resume.py)."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
from client_support import CLIENTS
from pepnet_client import PoseClient, Window, Windower
from pepnet_client.files import read_events
from server_support import N, ServerThread, direct, real_windows
from support import IJRR
from test_client_resume import COUNT, drive_external_session

BUILD = Path(os.environ.get("PEPNET_CPP_BUILD", CLIENTS.parent / "build" / "cpp"))
E2E, DRIVER = BUILD / "tests" / "pepnet_client_e2e", BUILD / "tests" / "pepnet_resume_driver"
EXAMPLE, DOCS_EXAMPLE = BUILD / "stream_file", BUILD / "consumer" / "docs_example"
FILE = IJRR / "shapes_rotation" / "events.txt"

pytestmark = pytest.mark.skipif(
    not all(p.is_file() for p in (E2E, DRIVER, EXAMPLE, DOCS_EXAMPLE)),
    reason=f"the C++ SDK is not built in {BUILD} (run `make clients-cpp`)",
)


def write_windows(path: Path, windows: list[dict[str, np.ndarray]]) -> str:
    path.write_text(json.dumps([{k: v.tolist() for k, v in w.items()} for w in windows]))
    return str(path)


def run_example(program: Path, target: str) -> subprocess.CompletedProcess[str]:
    """`program events.txt target` on the fixture file; it must succeed."""
    run = subprocess.run([str(program), str(FILE), target], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=8)
    yield s
    s.stop()


def test_cpp_sdk_against_a_real_server(server, tmp_path):
    windows = real_windows()[:12]
    (tmp_path / "expected.json").write_text(json.dumps(direct(windows).tolist()))
    env = {
        "PEPNET_TEST_GRPC": server.target,
        "PEPNET_TEST_WINDOWS": write_windows(tmp_path / "windows.json", windows),
        "PEPNET_TEST_EXPECTED": str(tmp_path / "expected.json"),
    }
    run = subprocess.run([str(E2E)], env=env, capture_output=True, text=True, timeout=300)
    report = run.stdout + run.stderr
    assert run.returncode == 0, report[-4000:]
    passed = re.search(r"\[  PASSED  \] (\d+) tests?", report)
    assert passed and int(passed.group(1)) >= 12 and "SKIPPED" not in report, report[-4000:]


def python_poses(target: str) -> dict[int, np.ndarray]:
    """The Python SDK's poses for the fixture file's windows: seq -> translation + quaternion."""
    windower = Windower(N)
    windows: list[Window] = [w for chunk in read_events(FILE) for w in windower.push(*chunk)]
    with PoseClient(grpc_target=target) as client:  # in requests of 8 windows, the server's max_windows
        poses = [p for i in range(0, len(windows), 8) for p in client.predict(windows[i : i + 8])]
    return {p.seq: np.array([*p.translation, *p.quaternion]) for p in poses}


def test_cpp_example_streams_a_file_with_the_python_sdks_poses(server):
    run = run_example(EXAMPLE, server.target)
    rows = [line.split() for line in run.stdout.splitlines()]
    expected = python_poses(server.target)
    assert [int(r[0]) for r in rows] == sorted(expected)  # one pose per window of the file, in order
    got = np.array([[float(v) for v in r[2:]] for r in rows])
    np.testing.assert_allclose(got, np.stack([expected[int(r[0])] for r in rows]), atol=1e-5)
    assert f"poses {len(rows)}, refused 0, given up 0" in run.stderr


def test_docs_example_built_against_the_installed_sdk_streams_a_file(server):
    run = run_example(DOCS_EXAMPLE, server.target)
    seqs = [int(m.group(1)) for line in run.stdout.splitlines() if (m := re.match(r"(\d+) \d+ ", line))]
    assert seqs == list(range(sum(1 for line in FILE.open() if line.strip()) // (N + 1)))


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_cpp_session_sigterm_and_sigkill_mid_stream(tmp_path: Path):
    windows = write_windows(tmp_path / "windows.json", real_windows())
    stats = drive_external_session([str(DRIVER)], Path(windows))["stats"]
    assert stats["gave_up"] == 0 and stats["poses"] == COUNT
    assert stats["resent"] > 0  # the windows B had taken when it died went again to the restarted A
    assert stats["max_buffered"] <= 32
