"""What the server answers: typed poses and the one error type of the SDK."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import grpc

from pepnet_client.proto_gen import pose_service_pb2 as pb


@dataclass(frozen=True)
class Pose:
    """The camera pose at a window's last event."""

    seq: int  # the window's seq, as sent
    timestamp_us: int  # the window's last timestamp
    translation: tuple[float, float, float]  # metres
    quaternion: tuple[float, float, float, float]  # Hamilton, scalar last (x, y, z, w)
    euler: tuple[float, float, float]  # radians, the model's Euler angles (x, y, z)
    compute_us: int  # the server's model time for the batch that held this window
    queue_us: int  # time the window waited in the server's batching queue
    batch_size: int  # windows in that batch

    @classmethod
    def from_message(cls, m: pb.Pose) -> Pose:
        t, q, e = m.translation, m.quaternion, m.euler
        return cls(
            m.seq, m.timestamp_us, (t.x, t.y, t.z), (q.x, q.y, q.z, q.w), (e.x, e.y, e.z),
            m.compute_us, m.queue_us, m.batch_size,
        )  # fmt: skip

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Pose:
        return cls(
            d["seq"], d["timestamp_us"], tuple(d["translation"]), tuple(d["quaternion"]), tuple(d["euler"]),
            d["compute_us"], d["queue_us"], d["batch_size"],
        )  # fmt: skip


class PoseError(Exception):
    """The server refused a request or window (or could not be reached).

    `message` is the server's `field: rule` text; `field` the offending field
    (e.g. "windows[1].x"); `reason` the server's error kind (e.g.
    "invalid_argument", "queue_full", "unavailable"); `http_status` or
    `grpc_code` what the door answered; `seq` the window's number for an error
    inside a stream; `retry_after_s` the server's hint (REST `Retry-After`,
    gRPC `retry-after` trailer) when it was busy or not ready.
    """

    def __init__(
        self,
        message: str,
        *,
        field: str | None = None,
        reason: str | None = None,
        http_status: int | None = None,
        grpc_code: grpc.StatusCode | None = None,
        seq: int | None = None,
        retry_after_s: float | None = None,
    ):
        super().__init__(message)
        self.message, self.field, self.reason = message, field, reason
        self.http_status, self.grpc_code, self.seq = http_status, grpc_code, seq
        self.retry_after_s = retry_after_s

    def __repr__(self) -> str:
        return f"PoseError({self.message!r}, field={self.field!r}, reason={self.reason!r})"

    @classmethod
    def from_rpc(cls, err: grpc.RpcError) -> PoseError:
        """A failed call: the status details, and the field and reason from the trailing metadata."""
        call: Any = err  # the errors grpc raises are also its Call objects
        trailer = dict(call.trailing_metadata() or ())
        code = call.code()
        reason = trailer.get("pepnet-reason") or code.name.lower()
        return cls(
            call.details() or code.name,
            field=trailer.get("pepnet-field"),
            reason=reason,
            grpc_code=code,
            retry_after_s=retry_after(trailer.get("retry-after")),
        )

    @classmethod
    def from_window_error(cls, e: pb.WindowError) -> PoseError:
        """One window of a stream refused (the stream goes on)."""
        code = next((c for c in grpc.StatusCode if c.value[0] == e.code), grpc.StatusCode.UNKNOWN)
        reason = e.reason or code.name.lower()  # the server's reason (queue_full, invalid_argument, ...)
        return cls(e.message, field=e.field or None, reason=reason, grpc_code=code, seq=e.seq)


def retry_after(value: str | bytes | None) -> float | None:
    """Seconds from a Retry-After value (delay-seconds; an HTTP date is not worth parsing here)."""
    if value is None:
        return None
    try:
        seconds = float(value)
    except ValueError:
        return None
    return seconds if seconds >= 0 else None
