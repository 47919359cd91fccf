"""The exported model's front end, written directly as ONNX nodes: normalisation, FPS and KNN.

One farthest point run of counts[0] steps serves every stage (see
pepnet.model.sampling.nested_centroids), and its distance rows are kept: the
KNN distances of every stage are rows and columns of them, so no distance is
computed twice. Each FPS step is a handful of operators on [B, N] planes of
x, y and t stacked as [3, B, N] (no reduction over a size-3 axis, no shape
arithmetic per step): ArgMax, Add and Gather for the chosen point, one Sub,
one Mul, a Split, two Add, a Squeeze, one Min. Distances are
((dx*dx + dy*dy) + dt*dt), the same bits as the PyTorch and NumPy code;
ArgMax and TopK take the lowest index among equal values, as PyTorch's
stable sort does, so every index matches exactly.

The steps run in one Loop, UNROLL steps per iteration: a few hundred nodes in
the file instead of thousands (session creation is fast in every runtime),
and the Loop's per-iteration cost is spread over UNROLL steps.

Portability: every gather is a Gather on a flat view (index + b * size), never
a GatherElements (onnx's ReferenceEvaluator cannot take more than 64 entries
along its axis, OpenVINO wants its indices shaped like the data), and every
Split names its sizes (tract reads no num_outputs).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from pepnet.model.config import PEPNetConfig

UNROLL = 16  # FPS steps per Loop iteration (docs/EXPORT.md: measured against 1, 4, 8, 32 and no Loop)


@dataclass
class GraphBuilder:
    """Appends nodes with fresh output names; constants become initializers."""

    prefix: str
    nodes: list[onnx.NodeProto] = field(default_factory=list)
    initializers: list[onnx.TensorProto] = field(default_factory=list)
    inline: bool = False  # constants as Constant nodes (a subgraph that names nothing outside itself)
    _count: list[int] = field(default_factory=lambda: [0])  # shared with sub-builders: unique names

    def _name(self, hint: str) -> str:
        self._count[0] += 1
        return f"{self.prefix}{hint}_{self._count[0]}"

    def op(self, op_type: str, *inputs: str, outputs: int = 1, name: str | None = None, **attrs) -> str:
        """Add one node; returns its output name (or the list of them when outputs > 1)."""
        outs = [name] if name else [self._name(op_type) for _ in range(outputs)]
        self.nodes.append(helper.make_node(op_type, list(inputs), outs, name=self._name(op_type), **attrs))
        return outs[0] if outputs == 1 else outs  # type: ignore[return-value]

    def const(self, value, dtype) -> str:
        name = self._name("const")
        tensor = numpy_helper.from_array(np.asarray(value, dtype=dtype), name)
        if self.inline:
            self.nodes.append(
                helper.make_node("Constant", [], [name], name=self._name("Constant"), value=tensor)
            )
        else:
            self.initializers.append(tensor)
        return name

    def ints(self, *values: int) -> str:
        return self.const(list(values), np.int64)

    def body(self) -> GraphBuilder:
        """A builder for a self-contained subgraph (OpenVINO takes every outer name a Scan body reads for
        one of its inputs, and then miscounts them)."""
        return GraphBuilder(self.prefix, inline=True, _count=self._count)

    def split(self, x: str, parts: int, axis: int) -> list[str]:
        """Split x into parts of size 1 along axis."""
        return self.op("Split", x, self.ints(*[1] * parts), outputs=parts, axis=axis)  # type: ignore[return-value]


def normalise(g: GraphBuilder, events: str, width: int, height: int) -> tuple[str, str, str]:
    """events [B, N, 3] (x px, y px, t us relative) -> planes x/w, y/h, t/t_last, each [B, N].

    The rule of pepnet.events.normalise: a window of equal timestamps (t_last
    not positive) gets t = 0. Float32 division of float32 operands rounds as
    NumPy's float64 division cast to float32 does, so the bits agree.
    """
    x, y, t = (g.op("Squeeze", p, g.ints(2)) for p in g.split(events, 3, axis=2))  # [B, N]
    t_last = g.op("Slice", t, g.ints(-1), g.ints(np.iinfo(np.int64).max), g.ints(1))  # [B, 1]
    zero, one = g.const(0.0, np.float32), g.const(1.0, np.float32)
    span = g.op("Where", g.op("Greater", t_last, zero), t_last, one)
    return (
        g.op("Div", x, g.const(float(width), np.float32)),
        g.op("Div", y, g.const(float(height), np.float32)),
        g.op("Div", t, span),
    )


@dataclass
class Batch:
    """Shape facts of the batch, computed once from a [B, N] plane."""

    n: int
    windows: str  # [B, 1] int64: b
    offsets: str  # [B, 1] int64: b * N


def batch_facts(g: GraphBuilder, plane: str, n: int) -> Batch:
    batch = g.op("Squeeze", g.op("Shape", plane, start=0, end=1), g.ints(0))  # []
    windows = g.op("Unsqueeze", g.op("Range", g.const(0, np.int64), batch, g.const(1, np.int64)), g.ints(1))
    return Batch(n, windows, g.op("Mul", windows, g.const(n, np.int64)))


def farthest_point_rows(
    g: GraphBuilder, planes: tuple[str, str, str], steps: int, b: Batch
) -> tuple[str, str]:
    """FPS from point 0: order [B, steps] (int64) and the distance rows [steps, B, N] of its points.

    Row i holds the squared distances of the i-th chosen point to all N points.
    The coordinates are stacked as [3, B, N], so that one Sub and one Mul serve
    all three; a Split and two Adds then sum them in the fixed order
    ((dx^2 + dy^2) + dt^2). The chosen point's coordinates come from one Gather
    on the flat [3, B * N] view, at index + b * N. A step computes the row of
    the point chosen before it, then picks the next; the nearest distance
    starts at +inf, so the first step's Min is its row, exactly.
    """
    stacked = g.op("Concat", *(g.op("Unsqueeze", p, g.ints(0)) for p in planes), axis=0)  # [3, B, N]
    flat = g.op("Reshape", stacked, g.ints(3, -1))  # [3, B * N]
    iterations = -(-steps // UNROLL)

    body = g.body()
    names = ("current", "nearest", "stacked", "flat", "offsets", "i")
    current, nearest, stacked_in, flat_in, offsets_in, counter_in = (f"{g.prefix}fps/{n}" for n in names)
    body_inputs = [current, nearest, stacked_in, flat_in, offsets_in]
    chosen, rows = [], []
    for _ in range(UNROLL):
        chosen.append(current)
        centre = body.op("Gather", flat_in, body.op("Add", current, offsets_in), axis=1)  # [3, B, 1]
        d = body.op("Sub", stacked_in, centre)
        dx2, dy2, dt2 = body.split(body.op("Mul", d, d), 3, axis=0)  # 3 x [1, B, N]
        row = body.op("Add", body.op("Add", dx2, dy2), dt2)  # [1, B, N]
        rows.append(row)
        nearest = body.op("Min", nearest, body.op("Squeeze", row, body.ints(0)))  # [B, N]
        current = body.op("ArgMax", nearest, axis=1, keepdims=1, select_last_index=0)  # [B, 1]
    # The state: the next point, the nearest distances, and the constant tensors passed through. The
    # counter must be read (offsets, unless i < 0): OpenVINO drops an unread scan input and then runs one
    # iteration, tract drops it and then fails for want of a scan input.
    never = body.op("Less", counter_in, body.const(0, np.int64))
    offsets_out = body.op("Where", never, counter_in, offsets_in)
    outs = [current, nearest, body.op("Identity", stacked_in), body.op("Identity", flat_in), offsets_out]
    outs.append(body.op("Reshape", body.op("Concat", *chosen, axis=1), body.ints(-1)))  # [B * UNROLL]
    outs.append(body.op("Concat", *rows, axis=0))  # [UNROLL, B, N]
    types = [TensorProto.INT64, TensorProto.FLOAT, TensorProto.FLOAT, TensorProto.FLOAT, TensorProto.INT64]
    graph = helper.make_graph(
        body.nodes,
        f"{g.prefix}fps",
        [  # no shapes: a runtime with a fixed batch must find no symbol to contradict
            *(helper.make_tensor_value_info(x, t, None) for x, t in zip(body_inputs, types, strict=True)),
            helper.make_tensor_value_info(counter_in, TensorProto.INT64, None),
        ],
        [
            *(helper.make_tensor_value_info(x, t, None) for x, t in zip(outs, types, strict=False)),
            helper.make_tensor_value_info(outs[5], TensorProto.INT64, None),
            helper.make_tensor_value_info(outs[6], TensorProto.FLOAT, None),
        ],
    )
    start = g.op("Mul", b.windows, g.const(0, np.int64))  # [B, 1] zeros: the earliest point
    far = g.op("Expand", g.const(np.inf, np.float32), g.op("Shape", planes[0]))  # [B, N]
    # Scan, not Loop: tract runs Scan only. Its one scan input just counts the iterations.
    counter = g.const(np.arange(iterations), np.int64)
    state = [start, far, stacked, flat, b.offsets]
    scan = g.op("Scan", *state, counter, outputs=len(state) + 2, body=graph, num_scan_inputs=1)
    # Reshapes that read the same whether a runtime stacks the scan outputs (the spec) or concatenates them
    chosen_all = g.op("Reshape", scan[5], g.ints(iterations, -1, UNROLL))  # [I, B, UNROLL]
    order = g.op("Reshape", g.op("Transpose", chosen_all, perm=[1, 0, 2]), g.ints(0, -1))  # [B, I * UNROLL]
    rows_all = g.op("Reshape", scan[6], g.ints(iterations * UNROLL, -1, b.n))  # [I * UNROLL, B, N]
    if iterations * UNROLL != steps:
        order = g.op("Slice", order, g.ints(0), g.ints(steps), g.ints(1))
        rows_all = g.op("Slice", rows_all, g.ints(0), g.ints(steps), g.ints(0))
    return order, rows_all


def ascending(g: GraphBuilder, values: str, k: int, axis: int = -1, sort: bool = True) -> tuple[str, str]:
    """The k smallest values and their indices along axis, ascending if sort.

    Ties go to the lower index (the TopK contract), so the set is that of a
    stable sort's first k even when sort is False (then in no set order).
    """
    out = g.op("TopK", values, g.ints(k), outputs=2, axis=axis, largest=0, sorted=int(sort))
    return out[0], out[1]


def rows_in_time_order(g: GraphBuilder, nearest: str, sort: str, b: Batch, size: int, k: int) -> str:
    """nearest [S, B, K] in FPS order, sort [B, S] (position -> FPS rank) -> [B, S, K] in time order.

    One Gather on the flat [B * S, K] view at sort + b * S (no product with the batch size: tract
    cannot fold a shape into a value there).
    """
    flat = g.op("Reshape", g.op("Transpose", nearest, perm=[1, 0, 2]), g.ints(-1, k))  # [B * S, K]
    return g.op("Gather", flat, g.op("Add", sort, g.op("Mul", b.windows, g.const(size, np.int64))), axis=0)


def sampling_graph(g: GraphBuilder, events: str, config: PEPNetConfig) -> tuple[str, list[tuple[str, str]]]:
    """Nodes from events [B, N, 3] to the network's input and indices.

    Returns the name of the normalised points [B, N, 3] and, per stage, the
    names of (centroids [B, S] int64, neighbours [B, S, K] int64), the same
    indices as PEPNet.sample.
    """
    width, height = config.sensor
    planes = normalise(g, events, width, height)
    points = g.op("Concat", *(g.op("Unsqueeze", p, g.ints(2)) for p in planes), axis=2)  # [B, N, 3]
    counts, n, k = config.centroids, config.num_points, config.k
    b = batch_facts(g, planes[0], n)
    order, rows = farthest_point_rows(g, planes, counts[0], b)  # [B, S1], [S1, B, N]; row i: order[:, i]

    samples: list[tuple[str, str]] = []
    previous_set = None  # original indices of the previous stage's points, sorted [B, S_prev]
    previous_sort = None  # the permutation that sorted them out of FPS order
    for stage, size in enumerate(counts):
        head = order if stage == 0 else g.op("Slice", order, g.ints(0), g.ints(size), g.ints(1))
        members, sort = ascending(g, head, size, axis=1)  # members[j] = head[sort[j]]
        if stage == 0:
            centroids = members
        else:  # positions in the previous stage's sorted set: invert its sort, keep this prefix
            _, rank = ascending(g, previous_sort, counts[stage - 1], axis=1)
            prefix = g.op("Slice", rank, g.ints(0), g.ints(size), g.ints(1))
            centroids, _ = ascending(g, prefix, size, axis=1)
        own_rows = rows if stage == 0 else g.op("Slice", rows, g.ints(0), g.ints(size), g.ints(0))
        if previous_set is None:
            distances = own_rows  # [S, B, N]
        else:  # the columns of the previous stage's points: [S, B, S_prev], one Gather on [S, B * N]
            flat_rows = g.op("Reshape", own_rows, g.ints(size, -1))
            distances = g.op("Gather", flat_rows, g.op("Add", previous_set, b.offsets), axis=1)
        _, nearest = ascending(g, distances, k, sort=False)  # [S, B, K], rows in FPS order
        nearest, _ = ascending(g, nearest, k)  # neighbours in time order
        samples.append((centroids, rows_in_time_order(g, nearest, sort, b, size, k)))
        previous_set, previous_sort = members, sort
    return points, samples
