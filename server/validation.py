"""Request validation: every window that reaches the batcher has passed these rules (the byte
layout of protobuf windows is in wire.py, the JSON models in schemas.py).

Each rule broken is a ServeError that names the field (`windows[2].x`) and the
rule (`must be < sensor width 240, got 300 at index 7`). The same rules hold for
JSON, protobuf and the Open Inference Protocol's tensors.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError

from pepnet.export.metadata import INPUT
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


def describe(value: Any) -> str:
    """A client's value, short enough for an error message."""
    if isinstance(value, float) and not math.isfinite(value):
        return f"{value} (NaN and infinities are not numbers JSON allows here)"
    if isinstance(value, int) and value.bit_length() > 128:  # JSON integers have any length
        return f"an integer of {value.bit_length()} bits"
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


def validation_error(err: ValidationError, where: str = "") -> ServeError:
    """pydantic's first error as ours: `windows[0].t[3]: input should be a valid integer, got 1.5`
    (where: the prefix of the validated object's fields, e.g. 'windows[0].')."""
    first = err.errors()[0]
    path = "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in first["loc"])
    loc = (where.rstrip(".") + path).lstrip(".") or "body"
    rule = first["msg"][0].lower() + first["msg"][1:]
    got = f", got {describe(first['input'])}" if first["type"] not in ("missing", "extra_forbidden") else ""
    return invalid(loc, f"{rule}{got}")


INT64 = np.iinfo(np.int64)


def _int_array(values: list[int], field: str) -> np.ndarray:
    try:
        return np.asarray(values, dtype=np.int64)
    except OverflowError:  # JSON integers are exact (the parser keeps big ones as they were sent)
        i, v = next((i, v) for i, v in enumerate(values) if not INT64.min <= v <= INT64.max)
        raise invalid(
            field, f"integer out of range: must fit in 64 bits (int64), got {describe(v)} at index {i}"
        ) from None


def windows_from_json(body: Any, limits: Limits) -> tuple[list[Window], str | None]:
    """A parsed JSON body (one window, {"windows": [...]}, or [...]) -> the windows and the model name."""
    model = None
    if isinstance(body, dict) and "windows" in body:
        try:
            envelope = Envelope.model_validate(body)
        except ValidationError as err:
            raise validation_error(err) from None
        raw, model, several = envelope.windows, envelope.model, True
    elif isinstance(body, list):  # a bare list of windows reads as the envelope's `windows`
        raw, several = body, True
    elif isinstance(body, dict):
        raw, several = [body], False
    else:
        raise invalid(
            "body", f"must be a window object, {{'windows': [...]}} or a list, got {type(body).__name__}"
        )
    check_count(len(raw), limits, "windows" if several else "body")
    # window by window: each validation is one call that holds the GIL, and the loop gets its turn
    # between windows (big bodies are parsed in a parser process)
    windows = []
    for i, item in enumerate(raw):
        where = f"windows[{i}]." if several else ""
        try:
            w = WindowJSON.model_validate(item)
        except ValidationError as err:
            raise validation_error(err, where) from None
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


def tensor_events(
    names: list[str],
    datatype: str,
    shape: list[int],
    limits: Limits,
    values: Callable[[int], npt.NDArray[np.float32]],
) -> npt.NDArray[np.float32]:
    """The events [B, N, 3] of an inference-protocol request, by the same rules on every door
    (REST JSON and binary, KServe gRPC raw and typed): one input `events`, FP32 [B, N, 3] within the
    limits. `values(count)` reads the door's encoding of the tensor's `count` numbers (flat, FP32)."""
    if names != [INPUT]:
        raise invalid("inputs", f"must be exactly one tensor named {INPUT!r}, got {names}")
    where = f"inputs[{INPUT}]"
    if datatype != "FP32":
        raise invalid(f"{where}.datatype", f"must be FP32, got {datatype!r}")
    n = limits.num_points
    if len(shape) != 3 or shape[1:] != [n, 3] or shape[0] < 0:
        raise invalid(f"{where}.shape", f"must be [B, {n}, 3], got {shape}")
    check_count(shape[0], limits, f"{where}.shape[0]")
    events = values(math.prod(shape)).reshape(shape)
    check_points(events, limits)
    return np.ascontiguousarray(events, dtype=np.float32)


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
            "unknown_model", f"model: no model {describe(name)} here; this server serves {served!r}", "model"
        )
