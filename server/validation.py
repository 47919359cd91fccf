"""Request validation: every window that reaches the batcher has passed these rules (the byte
layout of protobuf windows is in wire.py, the JSON models in schemas.py).

Each rule broken is a ServeError that names the field (`windows[2].x`) and the
rule (`must be < sensor width 240, got 300 at index 7`). The same rules hold for
JSON, protobuf and the Open Inference Protocol's tensors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from pepnet.server.core import ServeError, invalid
from pepnet.server.schemas import Envelope, WindowJSON


@dataclass(frozen=True)
class Limits:
    min_events: int
    max_events: int
    max_windows: int
    width: int
    height: int
    num_points: int


@dataclass(frozen=True)
class Window:
    """A valid window of M events: t int64 us, x and y pixel coordinates."""

    t: npt.NDArray[np.int64]
    x: npt.NDArray[np.uint16]
    y: npt.NDArray[np.uint16]
    seq: int

    @property
    def timestamp_us(self) -> int:
        return int(self.t[-1])


def check_window(arrays: dict[str, np.ndarray], seq: int, limits: Limits, where: str = "") -> Window:
    """arrays: t, x, y (and p, optional) as integer arrays; where: the field prefix, e.g. 'windows[2].'."""
    t = arrays["t"]
    m = len(t)
    if m == 0:
        raise invalid(f"{where}t", "a window must not be empty")
    for name, a in arrays.items():
        if len(a) != m:
            raise invalid(
                f"{where}{name}", f"has {len(a)} elements but t has {m}: all arrays need one per event"
            )
    if m < limits.min_events:
        raise invalid(f"{where}t", f"a window needs at least {limits.min_events} events, got {m}")
    if m > limits.max_events:
        raise invalid(f"{where}t", f"a window may hold at most {limits.max_events} events, got {m}")
    if t[0] < 0:
        raise invalid(f"{where}t", f"timestamps must be >= 0 microseconds, got {t[0]} at index 0")
    steps = np.diff(t)
    if (steps < 0).any():
        i = int(np.argmax(steps < 0)) + 1
        raise invalid(
            f"{where}t",
            f"timestamps must not decrease (time order), t[{i}] = {t[i]} < t[{i - 1}] = {t[i - 1]}",
        )
    for name, bound, what in (("x", limits.width, "width"), ("y", limits.height, "height")):
        a = arrays[name]
        bad = (a < 0) | (a >= bound)
        if bad.any():
            i = int(np.argmax(bad))
            raise invalid(
                f"{where}{name}", f"must be in [0, {bound}) (sensor {what}), got {a[i]} at index {i}"
            )
    p = arrays.get("p")
    if p is not None and ((p != 0) & (p != 1)).any():
        i = int(np.argmax((p != 0) & (p != 1)))
        raise invalid(f"{where}p", f"polarity must be 0 or 1, got {p[i]} at index {i}")
    return Window(
        t.astype(np.int64, copy=False), arrays["x"].astype(np.uint16), arrays["y"].astype(np.uint16), seq
    )


# --- JSON windows -------------------------------------------------------------------------


def _describe(value: Any) -> str:
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value} (NaN and infinities are not numbers JSON allows here)"
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


def _validation_error(err: ValidationError, where: str) -> ServeError:
    first = err.errors()[0]
    loc = where + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in first["loc"]).lstrip(".")
    rule = first["msg"][0].lower() + first["msg"][1:]
    got = f", got {_describe(first['input'])}" if first["type"] not in ("missing", "extra_forbidden") else ""
    return invalid(loc or "body", f"{rule}{got}")


def _int_array(values: list[int], field: str) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.int64)
    except OverflowError:
        raise invalid(field, "values must fit in a 64-bit integer") from None


def windows_from_json(body: Any, limits: Limits) -> tuple[list[Window], str | None]:
    """A parsed JSON body (one window, {"windows": [...]}, or [...]) -> the windows and the model name."""
    model = None
    if isinstance(body, dict) and "windows" in body:
        # the envelope first, then window by window: each validation is one call that holds the
        # GIL, and the loop gets its turn between windows (big bodies are parsed in a thread)
        try:
            envelope = Envelope.model_validate(body)
        except ValidationError as err:
            raise _validation_error(err, "") from None
        check_count(len(envelope.windows), limits, "windows")
        items = []
        for i, w in enumerate(envelope.windows):
            try:
                items.append(WindowJSON.model_validate(w))
            except ValidationError as err:
                raise _validation_error(err, f"windows[{i}].") from None
        prefix, model = "windows", envelope.model
    elif isinstance(body, list):
        try:
            items = [WindowJSON.model_validate(w) for w in body]
        except ValidationError as err:
            raise invalid(
                "body", f"every element of a JSON array must be a window ({err.errors()[0]['msg']})"
            ) from None
        prefix = ""
    elif isinstance(body, dict):
        try:
            items = [WindowJSON.model_validate(body)]
        except ValidationError as err:
            raise _validation_error(err, "") from None
        prefix = None
    else:
        raise invalid(
            "body", f"must be a window object, {{'windows': [...]}} or a list, got {type(body).__name__}"
        )
    check_count(len(items), limits, "windows" if prefix is not None else "body")
    windows = []
    for i, w in enumerate(items):
        where = "" if prefix is None else f"{prefix}[{i}]."
        given = {"t": w.t, "x": w.x, "y": w.y, "p": w.p}
        arrays = {name: _int_array(v, where + name) for name, v in given.items() if v is not None}
        windows.append(check_window(arrays, i if w.seq is None else w.seq, limits, where))
    return windows, model


def check_count(count: int, limits: Limits, field: str = "windows") -> None:
    if count == 0:
        raise invalid(field, "a request needs at least one window")
    if count > limits.max_windows:
        raise invalid(field, f"a request may carry at most {limits.max_windows} windows, got {count}")


# --- Open Inference Protocol tensors (already the model input) -----------------------------


def check_points(events: npt.NDArray[np.float32], limits: Limits) -> None:
    """events float32 [B, N, 3] of (x px, y px, t us since each window's first event)."""
    if not np.isfinite(events).all():
        raise invalid("inputs[events].data", "values must be finite (no NaN or infinity)")
    x, y, t = events[..., 0], events[..., 1], events[..., 2]
    for name, a, bound in (("x", x, limits.width), ("y", y, limits.height)):
        if ((a < 0) | (a >= bound)).any():
            raise invalid(
                "inputs[events].data", f"{name} (column {'xy'.index(name)}) must be in [0, {bound})"
            )
    if (t[:, 0] != 0).any():
        raise invalid("inputs[events].data", "t (column 2) must be 0 at each window's first event")
    if (np.diff(t, axis=1) < 0).any():
        raise invalid("inputs[events].data", "t (column 2) must not decrease within a window (time order)")


def require_model(name: str | None, served: str) -> None:
    if name and name != served:
        raise ServeError(
            "unknown_model", f"model: no model {_describe(name)} here; this server serves {served!r}", "model"
        )
