"""Write the shared test vectors of the client SDKs from the reference rule.

Every SDK cuts the device's event stream into windows and encodes them for the
wire; these vectors hold what `pepnet.events` (`cut_windows`, `sample_indices`,
`relative_points`) and `pepnet.server.wire.encode_window` make of real IJRR
events and of edge cases. An SDK pushes each stream into its windower in
chunks of every size listed and must get exactly these windows, indices,
points and bytes. filter.json holds what `pepnet.filter.PoseFilter` makes of
pose streams (every SDK's PoseFilter must give the same poses to 1e-12) and
the poses it refuses. tests/test_client_vectors.py regenerates them into a
temporary folder and fails when the committed ones differ.

    python clients/vectors/generate.py [OUT_DIR]
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from pepnet import filter as pose_filter
from pepnet.events import cut_windows, relative_points, sample_indices
from pepnet.model.data.ijrr import read_events
from pepnet.server.wire import encode_window

ROOT = Path(__file__).resolve().parents[2]
IJRR = ROOT / "tests" / "fixtures" / "ijrr"
OUT = Path(__file__).resolve().parent
CHUNKS = [1, 7, 1000, "all"]  # the chunk sizes a stream arrives in; "all": one push
SMALL_N = 8


def ijrr(name: str, start: int, count: int) -> dict[str, np.ndarray]:
    ev = read_events(IJRR / name / "events.txt", use_cache=False)
    return {k: np.asarray(getattr(ev, k))[start : start + count] for k in "txyp"}


def synthetic(t: np.ndarray, seed: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "t": np.asarray(t, dtype=np.int64),
        "x": rng.integers(0, 240, len(t)).astype(np.uint16),
        "y": rng.integers(0, 180, len(t)).astype(np.uint16),
        "p": rng.integers(0, 2, len(t)).astype(np.uint8),
    }


def window_vector(ev: dict[str, np.ndarray], start: int, stop: int, n: int, seq: int) -> dict[str, Any]:
    t, x, y = (ev[k][start:stop] for k in "txy")
    p = ev["p"][start:stop] if "p" in ev else None
    message = encode_window(t, x, y, p, seq)
    return {
        "seq": seq,
        "start": int(start),
        "stop": int(stop),
        "timestamp_us": int(t[-1]),
        "sample_indices": sample_indices(len(t), n).tolist(),
        # float32 values, written as the doubles they are exactly
        "relative_points": relative_points(t, x, y, n).astype(np.float64).tolist(),
        "encoded_hex": {
            "t": message.t.hex(),
            "x": message.x.hex(),
            "y": message.y.hex(),
            "p": message.p.hex(),
        },
        "message_hex": message.SerializeToString().hex(),
    }


def case(
    name: str,
    about: str,
    ev: dict[str, np.ndarray],
    n: int,
    *,
    first_seq: int = 0,
    schedules: list[list[int]] | None = None,
) -> dict[str, Any]:
    """A stream and its windows. `first_seq`: the windower's first number. `schedules`: explicit
    chunk sizes to push the stream in as well (0: an empty chunk), each summing to the stream's length.
    A stream without "p" in its events is pushed without polarities."""
    bounds = cut_windows(len(ev["t"]), n)
    for plan in schedules or []:
        assert sum(plan) == len(ev["t"]), (name, plan)
    return {
        "name": name,
        "about": about,
        "n": n,
        "first_seq": first_seq,
        "chunks": CHUNKS,
        "schedules": schedules or [],
        "events": {k: v.tolist() for k, v in ev.items()},
        "windows": [window_vector(ev, a, b, n, first_seq + i) for i, (a, b) in enumerate(bounds)],
        "tail": len(ev["t"]) - (int(bounds[-1, 1]) if len(bounds) else 0),
    }


def cases() -> list[dict[str, Any]]:
    n = SMALL_N
    out = [
        case(
            f"ijrr-{label}",
            f"{count} real events of shapes_rotation, N = {n}",
            ijrr("shapes_rotation", 0, count),
            n,
        )
        for label, count in [("0", 0), ("N", n), ("N+1", n + 1), ("2N+2", 2 * n + 2), ("3N+5", 3 * n + 5)]
    ]
    out.append(
        case(
            "ijrr-poster-200",
            "200 real events of poster_translation from event 1000, N = 8",
            ijrr("poster_translation", 1000, 200),
            n,
        )
    )
    out.append(
        case("equal-timestamps", "2N+2 events all at t = 5000 us", synthetic(np.full(2 * n + 2, 5000), 1), n)
    )
    out.append(
        case(
            "ties",
            "3N+5 events in runs of equal timestamps",
            synthetic(np.repeat(np.arange(10) * 3, 3)[:29], 2),
            n,
        )
    )
    big = 2**52 + np.arange(2 * n + 2) * 1000  # all eight bytes of t in use, still exact as a double
    out.append(case("large-timestamps", "2N+2 events near 2**52 us", synthetic(big, 3), n))
    # t - t0 beyond int32 (the C++ SDK samples through int32 and redoes such windows in int64): one
    # event exactly 2^31 us after its window's first, then a window of 2^38 + 12345 us steps (not
    # representable in float32) from below zero to above it, then a narrow window again
    start = -(2**40)
    wide = np.concatenate(
        [
            start + np.append(np.arange(n - 1) * 3, [2**31, 2**31 + 1]),
            start + 2**31 + 2 + np.arange(n + 1) * (2**38 + 12345),
            2**40 + np.arange(n + 4) * 1000,
        ]
    )
    out.append(case("wide-windows", "3N+5 events, t - t0 up to 2^41 us, across zero", synthetic(wide, 5), n))
    out.append(case("n-1", "N = 1: windows of two events", ijrr("boxes_rotation", 0, 7), 1))
    stream = ijrr("shapes_rotation", 0, 3 * n + 5)
    out.append(
        case(
            "empty-chunks-and-burst",
            "3N+5 real events: empty chunks, a tail of 5 pending, then one chunk that completes 3 windows",
            stream,
            n,
            schedules=[[0, 5, 0, 0, 3 * n, 0], [0, 0, 0, 3 * n + 5], [n, 0, 1, 0, 2 * n + 4]],
        )
    )
    no_p = {k: v for k, v in ijrr("poster_translation", 0, 2 * n + 3).items() if k != "p"}
    out.append(case("no-polarity", "2N+3 real events pushed without polarities", no_p, n))
    out.append(
        case(
            "first-seq",
            "2N+2 real events, windows numbered from 41",
            ijrr("boxes_rotation", 0, 2 * n + 2),
            n,
            first_seq=41,
        )
    )
    across = np.concatenate([np.arange(n - 1) * 10, np.full(4, 500), 600 + np.arange(n + 2) * 10])
    out.append(
        case(
            "equal-across-boundary",
            "equal timestamps on both sides of the first window boundary (events N-1..N+2)",
            synthetic(across, 4),
            n,
        )
    )
    huge = 200 * (n + 1) + 3
    out.append(
        case(
            "huge-chunk",
            f"{huge} real events: 200 windows from one push",
            ijrr("dynamic_translation", 0, huge),
            n,
        )
    )
    full = 1024
    out.append(
        case(
            "ijrr-1024",
            f"3N+5 real events of shapes_rotation, N = {full} (the served model's N)",
            ijrr("shapes_rotation", 0, 3 * full + 5),
            full,
        )
    )
    return out


def sampling() -> list[dict[str, Any]]:
    """sample_indices(m, n) for window sizes a client may send (M from N to the server's maximum)."""
    pairs = [(1, 1), (5, 4), (9, 8), (17, 8), (1025, 1024), (1500, 1024), (4096, 1024), (65536, 1024)]
    return [{"m": m, "n": n, "indices": sample_indices(m, n).tolist()} for m, n in pairs]


def refusals() -> list[dict[str, Any]]:
    """Chunks every SDK's windower refuses, with the one message each must give (the input rules of
    docs/CLIENTS.md). `chunks` are pushed in order; the last one is refused."""
    ok = {"t": [1, 2, 3], "x": [0, 1, 2], "y": [0, 1, 2]}
    safe = 2**53 - 1
    rules = [
        (
            "fraction",
            {**ok, "t": [1, 2.5, 3]},
            "t: must hold integers in [-9007199254740991, 9007199254740991], got 2.5 at index 1",
        ),
        (
            "beyond-2^53",
            {**ok, "t": [1, 2, safe + 1]},
            f"t: must hold integers in [-{safe}, {safe}], got {safe + 1} at index 2",
        ),
        ("x-negative", {**ok, "x": [0, -1, 2]}, "x: must hold integers in [0, 65535], got -1 at index 1"),
        (
            "y-too-big",
            {**ok, "y": [0, 1, 65536]},
            "y: must hold integers in [0, 65535], got 65536 at index 2",
        ),
        ("p-too-big", {**ok, "p": [0, 256, 1]}, "p: must hold integers in [0, 255], got 256 at index 1"),
        ("lengths", {**ok, "x": [0, 1]}, "events: t, x, y (and p) need the same length, got t 3, x 2, y 3"),
        (
            "lengths-p",
            {**ok, "p": [0, 1]},
            "events: t, x, y (and p) need the same length, got t 3, x 3, y 3, p 2",
        ),
    ]
    out = [{"name": name, "n": 4, "chunks": [chunk], "error": error} for name, chunk, error in rules]
    with_p = {**ok, "p": [0, 1, 1]}
    out.append(
        {
            "name": "p-then-none",
            "n": 4,
            "chunks": [with_p, ok],
            "error": "p: this stream's first chunk came with polarities; every chunk must do the same",
        }
    )
    out.append(
        {
            "name": "none-then-p",
            "n": 4,
            "chunks": [ok, with_p],
            "error": "p: this stream's first chunk came without polarities; every chunk must do the same",
        }
    )
    return out


def reader() -> list[dict[str, Any]]:
    """Seconds as written in events.txt files and the microseconds the reference reader makes of them
    (decimal digits rounded half up: pepnet.model.data.ijrr). The float shortcut int(t * 1e6) is
    1 us off on many of these."""
    from pepnet.model.data.ijrr import _micros

    texts = [
        "0",
        "0.0000005",
        "0.0000004999",
        "1.9999995",
        "12",
        "43.499029000",
        "43.499039001",
        "0.1",
        "0.7",
    ]
    for folder in sorted(IJRR.iterdir()):
        if (folder / "events.txt").is_file():
            with (folder / "events.txt").open() as f:
                texts += [next(f).split()[0] for _ in range(40)]
    return [{"text": text, "us": _micros(Path("events.txt"), 0, text)} for text in texts]


def filter_case(name: str, about: str, t_us: Any, xs: Any, qs: Any, **params: float) -> dict[str, Any]:
    f = pose_filter.PoseFilter(**params)  # type: ignore[arg-type]
    out = [f.update(int(t), x, q) for t, x, q in zip(t_us, xs, qs, strict=True)]
    return {
        "name": name,
        "about": about,
        "params": {k: getattr(f, k) for k in ("min_cutoff", "beta", "d_cutoff", "reset_gap_us")},
        "t_us": [int(t) for t in t_us],
        "translation": np.asarray(xs).tolist(),
        "quaternion": np.asarray(qs).tolist(),
        "out_translation": [x.tolist() for x, _ in out],
        "out_quaternion": [q.tolist() for _, q in out],
        "out_euler": [pose_filter.euler_xyz(q).tolist() for _, q in out],
    }


def filters() -> dict[str, Any]:
    """Pose streams through the reference filter (its defaults unless the case's `params` differ),
    and the poses every SDK's filter refuses (`error`: the field and rule, the message up to ", got")."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    noise = lambda n: Rotation.from_rotvec(rng.normal(0.0, 0.0116, (n, 3)))  # noqa: E731
    t = np.arange(300) * 1500  # the model's windows in a stream, 1.5 ms apart
    s = t * 1e-6
    still_x = np.array([0.1, -0.4, 1.2]) + rng.normal(0.0, 0.009, (200, 3))
    still_q = (noise(200) * Rotation.from_quat([0.1, 0.7, -0.2, 0.68])).as_quat()
    path_x = np.stack([np.sin(2 * s), 0.5 * s, np.cos(s)], axis=1) + rng.normal(0.0, 0.009, (300, 3))
    path_q = (noise(300) * Rotation.from_rotvec(np.outer(s, [0.3, 1.5, -0.6]))).as_quat()
    scaled_q = path_q * rng.choice([-3.0, -0.5, 1.0, 2.0], size=(300, 1))
    # Irregular times: equal, backwards (a new stream), exactly the reset gap (still smoothed), past it.
    steps = [0, 1500, 0, 1500, 700, -3000, 1500, 1500, 1_000_000, 1500, 1_000_001, 1500, 1, 3000, 2250]
    odd = (10_000 + np.cumsum(steps), rng.normal(0.0, 0.05, (15, 3)), Rotation.random(15, rng).as_quat())
    origin = np.zeros((12, 3))
    turns = Rotation.from_rotvec(np.outer(np.arange(12) * math.radians(170), [0.0, 0.0, 1.0])).as_quat()
    cases = [
        filter_case("still", "a still camera, the model's noise (9 mm, 0.67 deg)", t[:200], still_x, still_q),
        filter_case("moving", "a curved path, about 2 m/s and 1.6 rad/s, the same noise", t, path_x, path_q),
        filter_case("signs-and-norms", "the path, quaternions times -3, -0.5, 1 or 2", t, path_x, scaled_q),
        filter_case("times", "equal times, time going back, a gap of reset_gap_us and one past it", *odd),
        filter_case(
            "params",
            "the irregular times with min_cutoff 1, beta 0, d_cutoff 0.5 and a 2 ms reset gap",
            *odd,
            min_cutoff=1.0,
            beta=0.0,
            d_cutoff=0.5,
            reset_gap_us=2000,
        ),
        filter_case("half-turns", "170 deg steps about z, the shorter way round", t[:12], origin, turns),
        filter_case("late", "t near 2^52 us", 2**52 + t[:20], path_x[:20], path_q[:20]),
    ]
    bad = [
        ("translation-2", [0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
        ("translation-4", [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]),
        ("quaternion-3", [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]),
        ("quaternion-zero", [0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]),
    ]
    refusals = []
    for name, x, q in bad:
        try:
            pose_filter.PoseFilter().update(0, x, q)
        except ValueError as e:
            rule = str(e).split(", got")[0]
            refusals.append({"name": name, "translation": x, "quaternion": q, "error": rule})
        else:
            raise AssertionError(f"the reference filter took {name}")
    return {"cases": cases, "refusals": refusals}


def generate(out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    files = {
        "windows.json": {"cases": cases()},
        "sampling.json": {"cases": sampling()},
        "refusals.json": {"cases": refusals()},
        "reader.json": {"cases": reader()},
        "filter.json": filters(),
    }
    written = []
    for name, content in files.items():
        path = out / name
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(content, separators=(",", ":")) + "\n")
        tmp.replace(path)
        written.append(path)
    return written


if __name__ == "__main__":
    for path in generate(Path(sys.argv[1]) if len(sys.argv) > 1 else OUT):
        print(path, path.stat().st_size, "bytes")
