"""The wire (proto/pepnet/v1): the little-endian layout of an EventWindow's byte fields, both ways
(`encode_window` for a client, the decoding for the server), and messages to and from the server's
windows and results."""

from __future__ import annotations

from typing import Any

import numpy as np
import numpy.typing as npt
from google.protobuf.message import DecodeError

from pepnet.server.core import ServeError, invalid
from pepnet.server.model import Result
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.validation import Limits, Window, check_count, check_window

# The little-endian layout of the byte fields (proto/pepnet/v1/pose_service.proto).
DTYPES: dict[str, np.dtype[Any]] = {
    "t": np.dtype("<i8"),
    "x": np.dtype("<u2"),
    "y": np.dtype("<u2"),
    "p": np.dtype("u1"),
}


def encode_window(
    t: npt.ArrayLike, x: npt.ArrayLike, y: npt.ArrayLike, p: npt.ArrayLike | None = None, seq: int = 0
) -> pb.EventWindow:
    """A client's side: event arrays to an EventWindow in the wire's little-endian layout."""
    t = np.asarray(t, dtype=DTYPES["t"])
    return pb.EventWindow(
        num_events=len(t),
        t=t.tobytes(),
        x=np.asarray(x, dtype=DTYPES["x"]).tobytes(),
        y=np.asarray(y, dtype=DTYPES["y"]).tobytes(),
        p=b"" if p is None else np.asarray(p, dtype=DTYPES["p"]).tobytes(),
        seq=seq,
    )


def window_from_bytes(
    num_events: int, fields: dict[str, bytes], seq: int, limits: Limits, where: str = ""
) -> Window:
    """fields: the t, x, y (required) and p (may be empty) byte strings of an EventWindow."""
    arrays: dict[str, np.ndarray] = {}
    for name, dtype in DTYPES.items():
        raw = fields[name]
        if name == "p" and not raw:
            continue
        if len(raw) % dtype.itemsize:
            raise invalid(
                f"{where}{name}",
                f"byte length {len(raw)} is not a multiple of {dtype.itemsize} ({dtype.name} little-endian)",
            )
        arrays[name] = np.frombuffer(raw, dtype=dtype)
    if num_events != len(arrays["t"]):
        raise invalid(f"{where}num_events", f"is {num_events} but t holds {len(arrays['t'])} events")
    return check_window(arrays, seq, limits, where)


def window_from_message(w: pb.EventWindow, limits: Limits, where: str = "") -> Window:
    return window_from_bytes(w.num_events, {"t": w.t, "x": w.x, "y": w.y, "p": w.p}, w.seq, limits, where)


def windows_from_request(request: pb.PredictRequest, limits: Limits) -> list[Window]:
    check_count(len(request.windows), limits)
    return [window_from_message(w, limits, f"windows[{i}].") for i, w in enumerate(request.windows)]


def parse_request(body: bytes) -> pb.PredictRequest:
    """A binary REST body: the serialized PredictRequest."""
    request = pb.PredictRequest()
    try:
        request.ParseFromString(body)
    except DecodeError as err:
        raise ServeError(
            "malformed", f"body: not a serialized pepnet.v1.PredictRequest ({err})", "body"
        ) from None
    return request


def pose_message(seq: int, timestamp_us: int, r: Result) -> pb.Pose:
    t, q, e = r.translation.tolist(), r.quaternion.tolist(), r.euler.tolist()
    return pb.Pose(
        seq=seq,
        timestamp_us=timestamp_us,
        translation=pb.Vector3(x=t[0], y=t[1], z=t[2]),
        quaternion=pb.Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
        euler=pb.Vector3(x=e[0], y=e[1], z=e[2]),
        compute_us=round(r.compute_s * 1e6),
        queue_us=round(r.queue_s * 1e6),
        batch_size=r.batch_size,
    )


def predict_response(windows: list[Window], results: list[Result], model: str) -> pb.PredictResponse:
    """The PredictResponse of answered windows (gRPC Predict and the binary REST answer)."""
    return pb.PredictResponse(
        poses=[pose_message(w.seq, w.timestamp_us, r) for w, r in zip(windows, results, strict=True)],
        model=model,
    )
