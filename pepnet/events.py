"""The one definition of how an event window becomes network input.

Everything that turns events into points uses this module: the training data
pipeline, the server (which must not need torch, hence numpy only), the
benchmarks and the tests. The SDKs in other languages reproduce it and are
held to it by shared test vectors.

Rules (docs/DESIGN.md, sampling and windows):
- the stream is cut into consecutive, non-overlapping windows; a window closes
  at the first event that makes it hold more than N events, so every window
  holds N + 1 events and is labelled with the pose at its last event;
- a window of M >= N events is reduced to N events deterministically by taking
  index floor(i * M / N) for i = 0..N-1 (time order is kept);
- points are (x / width, y / height, (t - t_first) / (t_last - t_first)); a
  window whose timestamps are all equal gets t = 0 everywhere.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


class WindowError(ValueError):
    """A window that breaks one of the input rules; the message names field and rule."""


def cut_windows(num_events: int, n: int) -> npt.NDArray[np.int64]:
    """[W, 2] (start, stop) event-index ranges of the windows of a stream of num_events events.

    An incomplete tail (at most n events) is not a window yet: a streaming
    client keeps it and completes it with the next events.
    """
    if n <= 0:
        raise WindowError(f"n: must be positive, got {n}")
    size = n + 1
    starts = np.arange(0, num_events - size + 1, size, dtype=np.int64)
    return np.stack([starts, starts + size], axis=1)


def sample_indices(m: int, n: int) -> npt.NDArray[np.int64]:
    """Indices floor(i * m / n), i = 0..n-1, of the events kept from a window of m >= n."""
    if n <= 0:
        raise WindowError(f"n: must be positive, got {n}")
    if m < n:
        raise WindowError(f"events: a window needs at least {n} events, got {m}")
    # Integer arithmetic: exact for any realistic m, identical in every language.
    return (np.arange(n, dtype=np.int64) * m) // n


def relative_points(t: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, n: int) -> npt.NDArray[np.float32]:
    """Sample a window to n events: float32 [n, 3] of (x px, y px, t us since the window's first event).

    This is the layout of the exported model's `events` input; the model
    normalises inside the graph.
    """
    t = np.asarray(t, dtype=np.int64)
    idx = sample_indices(len(t), n)
    points = np.empty((n, 3), dtype=np.float32)
    points[:, 0] = np.asarray(x)[idx]
    points[:, 1] = np.asarray(y)[idx]
    points[:, 2] = t[idx] - t[idx[0]]
    return points


def normalise(points: npt.ArrayLike, width: int, height: int) -> npt.NDArray[np.float32]:
    """(x px, y px, t us relative) [..., n, 3] -> (x / w, y / h, t / t_last) in [0, 1], float32.

    t / t_last equals (t - t_first) / (t_last - t_first) because t is relative
    to the first event; a window of equal timestamps gets t = 0.
    """
    p = np.asarray(points, dtype=np.float64)
    t_last = p[..., -1:, 2]
    span = np.where(t_last > 0, t_last, 1.0)
    out = np.empty(p.shape, dtype=np.float32)
    out[..., 0] = p[..., 0] / width
    out[..., 1] = p[..., 1] / height
    out[..., 2] = p[..., 2] / span
    return out


def window_points(
    t: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, n: int, width: int, height: int
) -> npt.NDArray[np.float32]:
    """A raw window (t us, x, y) to the network's normalised float32 [n, 3] points."""
    return normalise(relative_points(t, x, y, n), width, height)
