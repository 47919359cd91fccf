"""The Python SDK's event-file reader (exact microseconds), its TUM writer, and `pepnet-client stream`
against a real server, with evo's own reader on the output; plus the wheel builds without writing into
the source tree."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import zipfile
from decimal import Decimal

import numpy as np
import pytest
from client_support import CLIENTS
from pepnet_client.cli import main
from pepnet_client.files import micros, read_events
from server_support import ServerThread
from support import IJRR

from pepnet.filter import smooth
from pepnet.model.data.ijrr import read_events as reference_read


def test_reader_gives_the_servers_microseconds_on_every_fixture():
    off_by_naive = 0
    for folder in sorted(IJRR.iterdir()):
        if not (folder / "events.txt").is_file():
            continue
        chunks = list(read_events(folder / "events.txt", chunk_events=1000))
        t = np.concatenate([c[0] for c in chunks])
        ref = reference_read(folder / "events.txt", use_cache=False)
        assert t.tolist() == np.asarray(ref.t).tolist(), folder.name
        assert np.concatenate([c[1] for c in chunks]).tolist() == np.asarray(ref.x).tolist()
        seconds = np.loadtxt(folder / "events.txt", usecols=0)
        off_by_naive += int(((seconds * 1e6).astype(np.int64) != t).sum())
    assert off_by_naive > 0  # the float shortcut is wrong on these files; the reader is not


@pytest.mark.parametrize(
    "text",
    ["0", "0.0000005", "0.0000004999", "43.499029000", "43.499039001", "1.9999995", "12", "1e-6", "-0.5"],
)
def test_micros_rounds_half_up_like_decimal(text):
    assert micros(text) == int((Decimal(text) * 1_000_000).to_integral_value(rounding="ROUND_HALF_UP"))


def test_micros_match_the_shared_vectors():
    cases = json.loads((CLIENTS / "vectors" / "reader.json").read_text())["cases"]
    assert [micros(c["text"]) for c in cases] == [c["us"] for c in cases]


def test_reader_names_file_and_line(tmp_path):
    bad = tmp_path / "events.txt"
    bad.write_text("0.1 1 2 1\n\n0.2 1 2\n")
    with pytest.raises(ValueError, match=r"events.txt:3: expected 4 columns \(t x y p\), got 3"):
        list(read_events(bad))
    bad.write_text("0.1 1 2 1\nabc 1 2 1\n")
    with pytest.raises(ValueError, match=r"events.txt:2: not a number of seconds: 'abc'"):
        list(read_events(bad))


def test_stream_command_writes_tum_lines_that_evo_reads(tmp_path):
    file_interface = pytest.importorskip("evo.tools.file_interface")
    source = IJRR / "shapes_rotation" / "events.txt"
    out, smoothed = tmp_path / "poses.txt", tmp_path / "smoothed.txt"
    server = ServerThread(max_windows=8, max_batch=1)  # batches of one: both runs get the same poses
    try:
        assert main(["stream", str(source), "--server", server.target, "--out", str(out), "--quiet"]) == 0
        command = ["stream", str(source), "--server", server.target, "--out", str(smoothed), "--quiet"]
        assert main([*command, "--smooth"]) == 0
    finally:
        server.stop()
    events = reference_read(source, use_cache=False)
    count = len(events.t) // 1025
    trajectory = file_interface.read_tum_trajectory_file(out)
    assert trajectory.num_poses == count
    expected = np.asarray(events.t)[1024 : count * 1025 : 1025] / 1e6  # each window's last event
    np.testing.assert_array_equal(trajectory.timestamps, expected)
    q = trajectory.orientations_quat_wxyz
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1, atol=1e-5)
    assert out.read_text().splitlines()[1].split()[0] == f"{expected[0]:.6f}"
    # --smooth: the reference filter over the raw poses (written exactly, repr)
    raw, filtered = (np.loadtxt(path, ndmin=2) for path in (out, smoothed))
    t_us = np.asarray(events.t)[1024 : count * 1025 : 1025]
    x, q = smooth(t_us, raw[:, 1:4], raw[:, 4:8])
    np.testing.assert_array_equal(filtered[:, 0], raw[:, 0])
    np.testing.assert_allclose(filtered[:, 1:], np.concatenate([x, q], axis=1), rtol=0, atol=1e-12)
    assert np.abs(filtered[:, 1:4] - raw[:, 1:4]).max() > 1e-4


@pytest.mark.network  # pip fetches hatchling for the isolated build
def test_wheel_builds_without_writing_into_the_source_tree(tmp_path):
    package = CLIENTS / "python"
    before = sorted(str(p.relative_to(package)) for p in package.rglob("*") if "__pycache__" not in p.parts)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(package)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr[-2000:]
    after = sorted(str(p.relative_to(package)) for p in package.rglob("*") if "__pycache__" not in p.parts)
    assert after == before  # no build/, no *.egg-info
    (wheel,) = tmp_path.glob("pepnet_client-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    for name in [
        "session.py",
        "local.py",
        "files.py",
        "cli.py",
        "py.typed",
        "proto_gen/pose_service_pb2.pyi",
    ]:
        assert f"pepnet_client/{name}" in names
    entry = next(n for n in names if n.endswith("entry_points.txt"))
    assert "pepnet-client = pepnet_client.cli:main" in zipfile.ZipFile(wheel).read(entry).decode()


NODE = shutil.which("node")
NPM = shutil.which("npm")


@pytest.mark.skipif(
    NODE is None or NPM is None or not (CLIENTS / "typescript" / "node_modules").is_dir(),
    reason="node, npm or the TypeScript SDK's node_modules missing (make clients-setup)",
)
def test_npm_package_is_built_by_prepack_and_has_both_entry_points():
    package = CLIENTS / "typescript"
    packed = subprocess.run(
        [str(NPM), "pack", "--dry-run", "--json", "--ignore-scripts=false"],
        cwd=package, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert packed.returncode == 0, packed.stderr[-2000:]
    files = {f["path"] for f in json.loads(packed.stdout[packed.stdout.index("[") :])[0]["files"]}
    wanted = ["src/index.js", "src/index.d.ts", "src/session.js", "src/local.js", "esm/index.mjs"]
    wanted += ["esm/index.d.mts", "proto/pepnet/v1/pose_service.proto"]
    assert {f"dist/{name}" for name in wanted} <= files
    assert not any(f.startswith("dist/test") for f in files)
    both = (
        "const cjs = require('./dist/src/index.js');"
        "import('./dist/esm/index.mjs').then((esm) => {"
        " if (esm.PoseError !== cjs.PoseError || esm.default !== cjs) process.exit(3);"
        " console.log(Object.keys(cjs).length); });"
    )
    run = subprocess.run([str(NODE), "-e", both], cwd=package, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0 and int(run.stdout) >= 10, run.stderr
