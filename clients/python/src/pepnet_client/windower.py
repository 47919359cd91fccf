"""Cutting the device's event stream into windows: the rule of `pepnet.events.cut_windows`.

Windows are consecutive and do not overlap; a window closes at the first event
that makes it hold more than N events, so each holds N + 1 events (the server
samples it to N and answers with the pose at its last event). Events arrive in
chunks of any size; the incomplete tail (at most N events) waits for the next
chunk. This is what dv-processing's `doEveryNumberOfEvents` and Metavision's
`n_events` slicing do, with windows of N + 1. The shared vectors in
clients/vectors hold this module to the reference rule.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from pepnet_client.proto_gen import pose_service_pb2 as pb

# The wire's little-endian layout (proto/pepnet/v1/pose_service.proto).
DTYPES: dict[str, np.dtype[Any]] = {
    "t": np.dtype("<i8"),
    "x": np.dtype("<u2"),
    "y": np.dtype("<u2"),
    "p": np.dtype("u1"),
}
NATIVE = {k: d.newbyteorder("=") for k, d in DTYPES.items()}  # what windows hold in memory


@dataclass(frozen=True, eq=False, slots=True)
class Window:
    """A window of M events: t int64 microseconds, x/y pixel coordinates, p polarities (or None)."""

    t: npt.NDArray[np.int64]
    x: npt.NDArray[np.uint16]
    y: npt.NDArray[np.uint16]
    p: npt.NDArray[np.uint8] | None = None
    seq: int = 0

    @classmethod
    def of(
        cls,
        t: npt.ArrayLike,
        x: npt.ArrayLike,
        y: npt.ArrayLike,
        p: npt.ArrayLike | None = None,
        seq: int = 0,
    ) -> Window:
        """A window from arrays of your own (checked like the windower's input)."""
        columns = {k: v.astype(NATIVE[k]) for k, v in _checked(t, x, y, p).items()}  # the window's own copies
        return cls(columns["t"], columns["x"], columns["y"], columns.get("p"), seq)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def timestamp_us(self) -> int:
        """The last event's time: the pose the server answers is the pose at it."""
        return int(self.t[-1])

    def points(self, n: int) -> npt.NDArray[np.float32]:
        """The model's input for this window, float32 [n, 3] of (x px, y px, t us since the first event):
        the events at index floor(i * M / n), i = 0..n-1 (what the server does; for the Open Inference
        Protocol route, which takes sampled windows)."""
        m = len(self.t)
        if not 0 < n <= m:
            raise ValueError(f"n: must be in [1, {m}] for a window of {m} events, got {n}")
        take = _sampling(m, n)
        out = np.empty((n, 3), dtype=np.float32)
        columns = out.T  # one view for the three columns (numpy's cost per call is most of the work)
        columns[0] = self.x[take]
        columns[1] = self.y[take]
        t = self.t[take]
        columns[2] = t - t[0]  # in int64, then one rounding to float32, as pepnet.events does
        return out

    def encode(self) -> pb.EventWindow:
        """The wire's EventWindow: the arrays as little-endian bytes."""
        return pb.EventWindow(
            num_events=len(self.t),
            t=_wire(self.t, "t"),
            x=_wire(self.x, "x"),
            y=_wire(self.y, "y"),
            p=b"" if self.p is None else _wire(self.p, "p"),
            seq=self.seq,
        )

    def to_json(self) -> dict[str, object]:
        """The REST JSON form of the window."""
        body: dict[str, object] = {"t": self.t.tolist(), "x": self.x.tolist(), "y": self.y.tolist()}
        if self.p is not None:
            body["p"] = self.p.tolist()
        body["seq"] = self.seq
        return body


class Windower:
    """Streaming windows of n + 1 events: `push` chunks of any size, get the windows they complete.

    Windows are numbered (`seq`) from `first_seq` on, in stream order; the
    server echoes the number in each pose.
    """

    def __init__(self, n: int, first_seq: int = 0):
        if n <= 0:
            raise ValueError(f"n: must be positive, got {n}")
        self.n, self.size = n, n + 1
        self.next_seq = first_seq
        self._tail: dict[str, np.ndarray] | None = None  # None until the first push fixes whether p is sent

    @property
    def pending(self) -> int:
        """Events waiting in the incomplete tail (0..n)."""
        return 0 if self._tail is None else len(self._tail["t"])

    def push(
        self, t: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, p: npt.ArrayLike | None = None
    ) -> list[Window]:
        """Append a chunk of events (in time order); return the windows it completes, oldest first."""
        chunk = _checked(t, x, y, p)
        if self._tail is None:
            self._tail = {k: np.empty(0, dtype=NATIVE[k]) for k in chunk}
        elif chunk.keys() != self._tail.keys():
            sent = "with" if "p" in self._tail else "without"
            raise ValueError(
                f"p: this stream's first chunk came {sent} polarities; every chunk must do the same"
            )
        held = len(self._tail["t"])
        total = held + len(chunk["t"])
        count = total // self.size  # = len(pepnet.events.cut_windows(total, n))
        cut = count * self.size
        # One copy of every event (the tail, then the chunk, cast to the wire's types on the way):
        # the windows are rows of it, never views of the caller's arrays, which a driver may reuse.
        rows, tail = {}, {}
        for k, v in chunk.items():
            # casting="unsafe" is exact here: _checked kept only values the wire's type holds
            events = np.concatenate([self._tail[k], v], dtype=NATIVE[k], casting="unsafe")
            rows[k] = events[:cut].reshape(count, self.size)
            tail[k] = events[cut:]
        self._tail = tail
        seq = self.next_seq
        self.next_seq += count
        polarities = rows["p"] if "p" in rows else [None] * count
        columns = zip(rows["t"], rows["x"], rows["y"], polarities, strict=True)
        return [_window(wt, wx, wy, wp, seq + i) for i, (wt, wx, wy, wp) in enumerate(columns)]


# The frozen dataclass's __init__ sets each field through object.__setattr__, half the cost of a
# push's windows; the windower's own windows are set through the slots' setters instead.
_SET_T, _SET_X, _SET_Y, _SET_P, _SET_SEQ = (vars(Window)[f].__set__ for f in ("t", "x", "y", "p", "seq"))


def _window(t: np.ndarray, x: np.ndarray, y: np.ndarray, p: np.ndarray | None, seq: int) -> Window:
    """Window(t, x, y, p, seq), for arrays push has made and checked."""
    w = object.__new__(Window)
    _SET_T(w, t)
    _SET_X(w, x)
    _SET_Y(w, y)
    _SET_P(w, p)
    _SET_SEQ(w, seq)
    return w


def sample_indices(m: int, n: int) -> npt.NDArray[np.int64]:
    """floor(i * m / n), i = 0..n-1: the events kept when a window of m >= n events is sampled to n."""
    return (np.arange(n, dtype=np.int64) * m) // n


@functools.lru_cache(maxsize=64)
def _sampling(m: int, n: int) -> slice | npt.NDArray[np.int64]:
    """sample_indices(m, n), computed once per (m, n): a slice when the indices are 0..n-1
    (a window of N + 1 sampled to N drops its last event), read-only indices otherwise."""
    idx = sample_indices(m, n)
    if idx[-1] == n - 1:  # strictly increasing from 0 (m >= n), so 0..n-1
        return slice(0, n)
    idx.flags.writeable = False
    return idx


def _wire(a: np.ndarray, name: str) -> bytes:
    """The column's little-endian bytes (no conversion copy when it is already in the wire's type)."""
    return a.astype(DTYPES[name], copy=False).tobytes()


# The input rules of every SDK (docs/CLIENTS.md, clients/vectors/refusals.json): integer values in
# these ranges, of any numeric type (a float array of whole microseconds is fine; seconds are not).
# t stops at 2^53 - 1 us (285 years), where JavaScript's numbers stop being exact.
MAX_T = 2**53 - 1
RANGES = {"t": (-MAX_T, MAX_T), "x": (0, 0xFFFF), "y": (0, 0xFFFF), "p": (0, 0xFF)}


def _checked(
    t: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, p: npt.ArrayLike | None
) -> dict[str, np.ndarray]:
    """The arrays as given (not copied), refusing what the conversion to the wire's types would change."""
    given = {"t": t, "x": x, "y": y} if p is None else {"t": t, "x": x, "y": y, "p": p}
    out = {}
    for name, values in given.items():
        a = np.asarray(values)
        if a.ndim != 1:
            raise ValueError(f"{name}: must be a one-dimensional array, got shape {a.shape}")
        lo, hi = RANGES[name]
        if a.size and a.dtype.kind not in "iuf":
            raise ValueError(f"{name}: must hold integers in [{lo}, {hi}], got {a.dtype} values")
        if a.size and not _fits(a, lo, hi):
            if a.dtype.kind == "f":
                bad = ~np.isfinite(a) | (a != np.floor(a)) | (a < lo) | (a > hi)
            else:
                bad = (a < lo) | (a > hi)
            i = int(np.argmax(bad))
            v = a[i].item()
            shown = int(v) if isinstance(v, float) and v.is_integer() else v
            raise ValueError(f"{name}: must hold integers in [{lo}, {hi}], got {shown} at index {i}")
        out[name] = a
    if len({len(a) for a in out.values()}) > 1:
        lengths = ", ".join(f"{k} {len(v)}" for k, v in out.items())
        raise ValueError(f"events: t, x, y (and p) need the same length, got {lengths}")
    return out


def _fits(a: np.ndarray, lo: int, hi: int) -> bool:
    """Every value an integer in [lo, hi]; without a pass over the data when the dtype says so
    (uint16 x from a camera driver), with two reductions for other integers."""
    if a.dtype.kind == "f":
        return bool(np.isfinite(a).all() and (a == np.floor(a)).all() and a.min() >= lo and a.max() <= hi)
    info = np.iinfo(a.dtype)
    return (info.min >= lo and info.max <= hi) or (int(a.min()) >= lo and int(a.max()) <= hi)
