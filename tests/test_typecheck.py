"""`make typecheck` resolves types across the sub-packages: a wrong argument to the server's own
classes, called from another module, is an error (with the folders checked one by one, or through
the editable install, `pepnet.server.*` was Any and this passed)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SNIPPET = """
from pepnet.server.engine import Engine
from pepnet.server.grpc_door import PoseServicer

def wrong(engine: Engine) -> None:
    PoseServicer(42)
    engine.submit("not windows", deadline=1.0)
"""


@pytest.mark.slow
def test_mypy_sees_through_the_folder_to_package_mapping(tmp_path):
    subprocess.run(["make", "-s", "mypy-tree"], cwd=ROOT, check=True)
    snippet = tmp_path / "snippet.py"
    snippet.write_text(SNIPPET)
    # `make typecheck`'s search path and options, so that its cache answers for pepnet: only the
    # snippet is checked again
    tree = ROOT / ".mypy_cache" / "pepnet-tree"
    out = subprocess.run(
        [sys.executable, "-m", "mypy", str(snippet)],
        cwd=ROOT,
        env={**os.environ, "MYPYPATH": f"{tree}:{ROOT / 'clients' / 'python' / 'src'}"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert 'Argument 1 to "PoseServicer" has incompatible type "int"; expected "Engine"' in out.stdout, (
        out.stdout
    )
    assert 'Argument 1 to "submit" of "Engine" has incompatible type "str"' in out.stdout, out.stdout
