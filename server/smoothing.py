"""A stream's poses smoothed over time, on request: StreamPoses with the metadata
`pepnet-filter: one-euro` runs the reference pose filter (pepnet.filter, its
defaults) over the stream's poses in the order they are answered, so a client
without an SDK filter gets the same poses the SDKs' PoseFilter gives. Without
the metadata (or with `none`) the poses are the model's own.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from pepnet.filter import PoseFilter, euler_xyz
from pepnet.server.core import invalid
from pepnet.server.proto_gen import pose_service_pb2 as pb

METADATA = "pepnet-filter"
Smooth = Callable[[pb.StreamPosesResponse], pb.StreamPosesResponse]


def stream_filter(metadata: Iterable[tuple[str, str | bytes]] | None) -> Smooth:
    """What to do to each answer of the stream; a ServeError (invalid_argument) for a bad value."""
    values = [v for k, v in metadata or () if k == METADATA]
    if len(values) > 1:
        raise invalid(METADATA, f"must be given once, got {len(values)} values")
    value = values[0] if values else "none"
    if value == "none":
        return lambda response: response
    if value != "one-euro":
        raise invalid(METADATA, f"must be 'one-euro' or 'none', got {value!r}")
    f = PoseFilter()

    def smooth(response: pb.StreamPosesResponse) -> pb.StreamPosesResponse:
        if response.HasField("pose"):  # a refused window passes through and leaves the filter as it is
            p = response.pose
            t, q, e = p.translation, p.quaternion, p.euler
            x, r = f.update(p.timestamp_us, [t.x, t.y, t.z], [q.x, q.y, q.z, q.w])
            t.x, t.y, t.z = x.tolist()
            q.x, q.y, q.z, q.w = r.tolist()
            e.x, e.y, e.z = euler_xyz(r).tolist()
        return response

    return smooth
