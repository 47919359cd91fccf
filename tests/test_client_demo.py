"""`pepnet demo` end to end on a short stretch: the bundled model served by `pepnet serve`, the
benchmark's simulated events streamed through the Python SDK, errors against ground truth, the PNG."""

from __future__ import annotations

import json

from client_support import CLIENTS  # noqa: F401  (puts the SDK on sys.path)

from pepnet.demo import run


def test_demo_streams_scores_and_plots(tmp_path, capsys):
    result = run(tmp_path, windows=24)
    assert result["windows"] == 24 and result["poses_per_s"] > 0
    assert 0 < result["median_translation_m"] < 1 and 0 < result["median_rotation_deg"] < 90
    png = (tmp_path / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert json.loads((tmp_path / "demo.json").read_text()) == result
    lines = (tmp_path / "poses.txt").read_text().splitlines()
    assert len(lines) == 1 + 24
    out = capsys.readouterr().out
    assert "median error" in out and "poses/s over gRPC" in out
