"""The ten-line examples of docs/CLIENTS.md run as written (a real server's target and a fixture file
put in), in Python and, as an ES module, in TypeScript: one printed pose per window of the file."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from client_support import CLIENTS
from server_support import N, ServerThread
from support import IJRR

DOC = Path(__file__).resolve().parent.parent / "docs" / "CLIENTS.md"
FILE = IJRR / "shapes_rotation" / "events.txt"
ESM = CLIENTS / "typescript" / "dist" / "esm" / "index.mjs"


def example(language: str, needle: str) -> str:
    blocks = re.findall(rf"```{language}\n(.*?)```", DOC.read_text(), re.S)
    (block,) = [b for b in blocks if needle in b]
    assert len(block.strip().splitlines()) <= 11  # "a ten-line example"
    return block


@pytest.fixture(scope="module")
def server():
    s = ServerThread()
    yield s
    s.stop()


def windows_in_file() -> int:
    return sum(1 for line in FILE.open() if line.strip()) // (N + 1)


def seqs(lines: list[str]) -> list[int]:
    """The seq of each printed pose (`seq timestamp [translation] [quaternion]`, maybe wrapped)."""
    return [int(m.group(1)) for line in lines if (m := re.match(r"(\d+) \d+ [\[(]", line))]


def run(cmd: list[str], cwd: Path) -> list[str]:
    done = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout.splitlines()


def test_python_example_streams_a_file(server, tmp_path):
    code = example("python", "read_events(").replace("127.0.0.1:50051", server.target)
    (tmp_path / "events.txt").symlink_to(FILE)
    (tmp_path / "example.py").write_text(code)
    src = str(CLIENTS / "python" / "src")
    lines = run(
        [sys.executable, "-c", f"import sys; sys.path.insert(0, {src!r}); exec(open('example.py').read())"],
        tmp_path,
    )
    assert seqs(lines) == list(range(windows_in_file()))


@pytest.mark.skipif(shutil.which("node") is None or not ESM.is_file(), reason="node or the built SDK missing")
def test_typescript_example_streams_a_file_as_an_es_module(server, tmp_path):
    code = example("ts", "readEvents(").replace("127.0.0.1:50051", server.target)
    code = code.replace('"@pepnet/client"', f'"{ESM.as_uri()}"')
    (tmp_path / "events.txt").symlink_to(FILE)
    (tmp_path / "example.mjs").write_text(code)
    lines = run([str(shutil.which("node")), "example.mjs"], tmp_path)
    assert seqs(lines) == list(range(windows_in_file()))
