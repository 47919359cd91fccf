"""The shared vectors of the client SDKs (clients/vectors) are what the reference rule makes today."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np

from pepnet.events import cut_windows

VECTORS = Path(__file__).resolve().parent.parent / "clients" / "vectors"


def _generator():
    spec = importlib.util.spec_from_file_location("client_vectors_generate", VECTORS / "generate.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_committed_vectors_match_the_reference(tmp_path):
    fresh = _generator().generate(tmp_path)
    assert sorted(p.name for p in fresh) == [
        "filter.json",
        "reader.json",
        "refusals.json",
        "sampling.json",
        "windows.json",
    ]
    for path in fresh:
        assert path.read_bytes() == (VECTORS / path.name).read_bytes(), (
            f"clients/vectors/{path.name} is stale: run `python clients/vectors/generate.py` and commit it"
        )


def test_vectors_cover_the_edge_cases():
    cases = {c["name"]: c for c in json.loads((VECTORS / "windows.json").read_text())["cases"]}
    small = [c for c in cases.values() if c["n"] == 8]
    assert {len(c["events"]["t"]) for c in small} >= {0, 8, 9, 18, 29}
    assert all(c["chunks"] == [1, 7, 1000, "all"] for c in cases.values())
    assert cases["ijrr-1024"]["n"] == 1024 and len(cases["ijrr-1024"]["windows"]) == 3
    equal = cases["equal-timestamps"]
    assert all(p[2] == 0 for w in equal["windows"] for p in w["relative_points"])
    for c in cases.values():  # windows of N + 1 events back to back, the tail left over
        bounds = [[w["start"], w["stop"]] for w in c["windows"]]
        assert bounds == cut_windows(len(c["events"]["t"]), c["n"]).tolist()
        assert c["tail"] == len(c["events"]["t"]) - (bounds[-1][1] if bounds else 0) <= c["n"]
    assert max(cases["large-timestamps"]["events"]["t"]) >= 2**52  # every byte of t in use
    assert np.asarray(cases["ijrr-N"]["events"]["x"]).max() < 240
    burst = cases["empty-chunks-and-burst"]  # empty chunks, a chunk completing windows behind a tail
    assert all(0 in plan for plan in burst["schedules"]) and len(burst["windows"]) == 3
    assert "p" not in cases["no-polarity"]["events"]
    assert all(w["encoded_hex"]["p"] == "" for w in cases["no-polarity"]["windows"])
    assert [w["seq"] for w in cases["first-seq"]["windows"]] == [41, 42]
    across = cases["equal-across-boundary"]["events"]["t"]
    assert across[7] == across[8] == across[9] == across[10]  # window 0 ends at event 8, window 1 starts at 9
    assert len(cases["huge-chunk"]["windows"]) == 200
    refusals = {c["name"] for c in json.loads((VECTORS / "refusals.json").read_text())["cases"]}
    assert {"fraction", "beyond-2^53", "lengths", "p-then-none", "none-then-p"} <= refusals
    times = json.loads((VECTORS / "reader.json").read_text())["cases"]
    assert sum(int(float(c["text"]) * 1e6) != c["us"] for c in times) > 10  # the float shortcut fails here


def test_filter_vectors_cover_the_edge_cases():
    filters = json.loads((VECTORS / "filter.json").read_text())
    cases = {c["name"]: c for c in filters["cases"]}
    steps = np.diff(cases["times"]["t_us"])
    assert {0, 1_000_000, 1_000_001} <= set(steps.tolist()) and steps.min() < 0  # equal, gap, past it, back
    scaled, path = (np.asarray(cases[k]["quaternion"]) for k in ("signs-and-norms", "moving"))
    norms = np.linalg.norm(scaled, axis=1)
    assert norms.min() < 0.9 and norms.max() > 1.1
    assert set(np.sign(np.sum(scaled * path, axis=1)).tolist()) == {-1.0, 1.0}
    params = cases["params"]["params"]
    assert params == {"min_cutoff": 1.0, "beta": 0.0, "d_cutoff": 0.5, "reset_gap_us": 2000}
    assert min(cases["late"]["t_us"]) >= 2**52
    for c in cases.values():  # the filter moved every case's poses
        moved = [np.abs(np.subtract(c[f"out_{k}"], c[k])).max() for k in ("translation", "quaternion")]
        assert max(moved) > 1e-3, c["name"]
    assert {r["error"] for r in filters["refusals"]} == {
        "translation: must hold 3 numbers",
        "quaternion: must hold 4 numbers (x, y, z, w)",
        "quaternion: must be finite with a nonzero norm",
    }
