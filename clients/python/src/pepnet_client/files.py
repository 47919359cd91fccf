"""Event files in, pose files out.

`read_events` reads an IJRR / RPG `events.txt` (one event per line: `t x y p`, t
in seconds as decimal text) in chunks, with t converted to integer microseconds
exactly: the decimal digits are read as written and rounded half up at the
microsecond, as the server's reader does (`pepnet.model.data.ijrr`). The float
shortcut `(t_s * 1e6).astype(int64)` truncates 43.499029 s to 43499028 us, one
microsecond early, on about half of the events of most fixture files.

`write_tum` writes poses as TUM / IJRR `groundtruth.txt` lines, `t tx ty tz qx
qy qz qw` (seconds, metres, scalar-last quaternion), which `evo` reads
(`evo_traj tum poses.txt`).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterable, Iterator
from decimal import Decimal, InvalidOperation
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pepnet_client.pose import Pose

Chunk = tuple[npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64], npt.NDArray[np.int64]]


def micros(text: str) -> int:
    """Seconds as decimal text -> integer microseconds, rounded half up (ValueError naming the rule)."""
    whole, dot, frac = text.partition(".")
    if whole.isdigit() and (not dot or frac.isdigit()) and "e" not in text.lower():
        digits = (frac + "0000000")[:7]
        return int(whole) * 1_000_000 + int(digits[:6]) + (digits[6] >= "5")
    try:
        value = Decimal(text)  # signs, exponents: the slow exact way
    except InvalidOperation:
        raise ValueError(f"not a number of seconds: {text!r}") from None
    if not value.is_finite():
        raise ValueError(f"not a number of seconds: {text!r}")
    return int((value * 1_000_000).to_integral_value(rounding="ROUND_HALF_UP"))


def read_events(path: str | Path, chunk_events: int = 100_000) -> Iterator[Chunk]:
    """(t us, x, y, p) int64 arrays of at most `chunk_events` events each, in file order; blank
    lines are skipped, anything else that is not `t x y p` raises ValueError naming file and line."""
    path = Path(path)
    if chunk_events < 1:
        raise ValueError(f"chunk_events: must be at least 1, got {chunk_events}")
    rows: list[tuple[int, int, int, int]] = []
    with path.open(encoding="utf-8", errors="replace") as f:
        for number, line in enumerate(f, start=1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 4:
                raise ValueError(f"{path}:{number}: expected 4 columns (t x y p), got {len(fields)}")
            try:
                rows.append((micros(fields[0]), int(fields[1]), int(fields[2]), int(fields[3])))
            except ValueError as err:
                raise ValueError(f"{path}:{number}: {err}") from None
            if len(rows) == chunk_events:
                yield _chunk(rows)
                rows = []
    if rows:
        yield _chunk(rows)


def _chunk(rows: list[tuple[int, int, int, int]]) -> Chunk:
    a = np.array(rows, dtype=np.int64)
    return a[:, 0], a[:, 1], a[:, 2], a[:, 3]


def tum_line(pose: Pose) -> str:
    """`t tx ty tz qx qy qz qw`, t in seconds written exactly from the microseconds."""
    s, us = divmod(pose.timestamp_us, 1_000_000)
    values = " ".join(repr(v) for v in (*pose.translation, *pose.quaternion))
    return f"{s}.{us:06d} {values}"


def write_tum(path: str | Path, poses: Iterable[Pose]) -> int:
    """Write the poses as TUM lines to `path` (a temporary name, then renamed); the count written."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent or ".")
    count = 0
    try:
        with os.fdopen(fd, "w") as f:
            f.write("# timestamp tx ty tz qx qy qz qw\n")
            for pose in poses:
                f.write(tum_line(pose) + "\n")
                count += 1
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return count
