"""`pepnet demo` end to end on a short stretch: the bundled model served by `pepnet serve`, the
events of a path it never saw streamed through the Python SDK, raw and filtered errors against
ground truth, the PNG."""

from __future__ import annotations

import json

from client_support import CLIENTS  # noqa: F401  (puts the SDK on sys.path)

from pepnet.demo import run


def test_demo_streams_scores_and_plots(tmp_path, capsys):
    from pepnet.demo import MODEL
    from pepnet.export.metadata import read_metadata

    result = run(tmp_path, windows=24)
    assert result["windows"] == 24 and result["poses_per_s"] > 0
    for kind in ("raw", "filtered"):
        assert 0 < result[kind]["median_translation_m"] < 1 and 0 < result[kind]["median_rotation_deg"] < 90
    # the path is in the model's scene and is not one it was trained on
    metadata = read_metadata(MODEL)
    assert (result["scene"], result["scene_seed"]) == (metadata.scene, metadata.scene_seed)
    assert result["motion_seed"] not in {p["motion_seed"] for p in metadata.training_data["scene"]["paths"]}
    png = (tmp_path / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert json.loads((tmp_path / "demo.json").read_text()) == result
    raw = (tmp_path / "poses.txt").read_text().splitlines()
    filtered = (tmp_path / "poses-filtered.txt").read_text().splitlines()
    assert len(raw) == len(filtered) == 1 + 24
    # the filter starts at the first pose (its quaternion normalised) and smooths the later ones
    assert raw[1].split()[:4] == filtered[1].split()[:4] and raw[5].split()[1:4] != filtered[5].split()[1:4]
    out = capsys.readouterr().out
    assert "never saw" in out and "filtered" in out and "poses/s over gRPC" in out
