"""The JSON bodies of the REST door, one pydantic model each: the /v1/poses request and answer, the
error body of every door, and the Open Inference Protocol's request. The OpenAPI document is built
from these (rest.py adds the server's limits); the rules they cannot state are in validation.py."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from pepnet.server.model import Result

UINT64_MAX = 2**64 - 1  # seq is a uint64 on the wire


class WindowJSON(BaseModel):
    """One window as JSON arrays: one element per event, in time order."""

    model_config = ConfigDict(extra="forbid", strict=True)

    t: list[int] = Field(description="timestamps, integer microseconds, non-decreasing")
    x: list[int] = Field(description="pixel columns, 0 <= x < sensor width")
    y: list[int] = Field(description="pixel rows, 0 <= y < sensor height")
    p: list[int] | None = Field(
        None, description="polarities 0/1, as many as t (optional: the model does not use them)"
    )
    seq: int | None = Field(
        None,
        ge=0,
        le=UINT64_MAX,
        description="your sequence number, echoed in the pose: a JSON integer (1.0 is refused)",
    )


class PoseRequestJSON(BaseModel):
    """Several windows; a bare window object, or a JSON array of them, are accepted too."""

    model_config = ConfigDict(extra="forbid", strict=True)

    windows: list[WindowJSON]
    model: str | None = Field(None, description="the served model's name (optional)")


class Envelope(BaseModel):
    """PoseRequestJSON with its windows left for WindowJSON, one at a time."""

    model_config = ConfigDict(extra="forbid", strict=True)

    windows: list[Any]
    model: str | None = None


class PoseJSON(BaseModel):
    """The camera pose at a window's last event."""

    seq: int = Field(description="the window's seq, as sent (its index in the request when not sent)")
    timestamp_us: int = Field(description="the window's last timestamp")
    translation: list[float] = Field(min_length=3, max_length=3, description="metres")
    quaternion: list[float] = Field(min_length=4, max_length=4, description="x, y, z, w")
    euler: list[float] = Field(min_length=3, max_length=3, description="radians")
    compute_us: int = Field(description="model time of the batch that held this window")
    queue_us: int = Field(description="time the window waited for its batch")
    batch_size: int = Field(description="windows in that batch")

    @classmethod
    def of(cls, seq: int, timestamp_us: int, r: Result) -> dict[str, Any]:
        """The JSON object of one answered window (built unvalidated: the numbers are the server's)."""
        return cls.model_construct(
            seq=seq,
            timestamp_us=timestamp_us,
            translation=r.translation.tolist(),
            quaternion=r.quaternion.tolist(),
            euler=r.euler.tolist(),
            compute_us=round(r.compute_s * 1e6),
            queue_us=round(r.queue_s * 1e6),
            batch_size=r.batch_size,
        ).model_dump()


class PoseResponseJSON(BaseModel):
    poses: list[PoseJSON]
    model: str


class ErrorJSON(BaseModel):
    """Every refusal, on every REST route: `error` is the Open Inference Protocol's field."""

    error: str = Field(
        description="`field: rule`, e.g. `x: must be in [0, 240) (sensor width), got 300 at index 0`"
    )
    reason: str = Field(description="the reason's name, the same on gRPC (pepnet-reason) and in the metrics")
    field: str | None = Field(description="the offending field, when there is one")


class InputParameters(BaseModel):
    """An input's parameters; other ones are allowed (the protocol's parameters are open)."""

    model_config = ConfigDict(extra="allow", strict=True)

    binary_data_size: int | None = Field(
        default=None, ge=0, description="bytes of this tensor after the JSON header (binary tensor extension)"
    )


class TensorIn(BaseModel):
    """An input tensor, typed as the protocol says: `shape` integers, `data` numbers (flat in
    row-major order, or nested), never strings or booleans for FP32."""

    model_config = ConfigDict(extra="allow", strict=True)

    name: str
    datatype: str
    shape: list[int]
    parameters: InputParameters = Field(default_factory=InputParameters)
    data: list[Any] | None = None


class OutputParameters(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)

    binary_data: bool | None = Field(default=None, description="this output as binary tensor data")


class OutputWanted(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)

    name: str
    parameters: OutputParameters = Field(default_factory=OutputParameters)


class RequestParameters(BaseModel):
    model_config = ConfigDict(extra="allow", strict=True)

    binary_data_output: bool | None = Field(default=None, description="every output as binary tensor data")


class InferRequest(BaseModel):
    """The Open Inference Protocol's inference request (the binary tensor extension appends raw
    tensor bytes after this JSON header)."""

    model_config = ConfigDict(extra="allow", strict=True)

    id: str | None = None
    parameters: RequestParameters = Field(default_factory=RequestParameters)
    inputs: list[TensorIn] = Field(min_length=1, max_length=1)
    outputs: list[OutputWanted] | None = None
