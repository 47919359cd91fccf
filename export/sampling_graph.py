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
stable sort does, so every index matches exactly; at the kth neighbour the
graph makes that choice itself (nearest_in_index_order), as OpenVINO's TopK
does not keep to it.

The steps run in one Scan, UNROLL steps per iteration: a few hundred nodes in
the file instead of thousands (session creation is fast in every runtime),
and the per-iteration cost is spread over UNROLL steps. Scan, not Loop: tract
has no Loop. The body names nothing outside itself (OpenVINO miscounts a
Scan's inputs otherwise), and its one scan input is read (an unread one is
dropped by OpenVINO, which then runs one iteration, and by tract, which fails).

Portability: every gather is a Gather on a flat view (index + b * size), never
a GatherElements (onnx's ReferenceEvaluator cannot take more than 64 entries
along its axis, OpenVINO wants its indices shaped like the data), every Split
names its sizes (tract reads no num_outputs), and the normalising division is
exact in integer arithmetic (divide_exactly), as some runtimes' Div is not.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from pepnet.model.config import PEPNetConfig

UNROLL = 4  # FPS steps per Scan iteration: as fast as 16 and 144 fewer nodes to load (docs/EXPORT.md)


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


def normalise(g: GraphBuilder, events: str, width: int, height: int) -> str:
    """events [B, N, 3] (x px, y px, t us relative) -> x/w, y/h, t/t_last stacked as [3, B, N].

    The rule of pepnet.events.normalise: a window of equal timestamps (t_last
    not positive) gets t = 0. Float32 division of float32 operands rounds as
    NumPy's float64 division cast to float32 does, so the bits agree, in
    every runtime: see divide_exactly.
    """
    planes = g.op("Transpose", events, perm=[2, 0, 1])  # [3, B, N]
    t_last = g.op(
        "Slice", planes, g.ints(2, -1), g.ints(3, np.iinfo(np.int64).max), g.ints(0, 2)
    )  # [1, B, 1]
    span = g.op("Where", g.op("Greater", t_last, g.const(0.0, np.float32)), t_last, g.const(1.0, np.float32))
    is_time = g.const(np.array([False, False, True]).reshape(3, 1, 1), np.bool_)
    sensor = g.const(np.array([width, height, 1]).reshape(3, 1, 1), np.float32)
    return divide_exactly(g, planes, g.op("Where", is_time, span, sensor))  # divisors [3, B, 1]


DIGIT = 6  # bits per long-division digit
EXACT_LIMIT = 2**24  # divisors below it, integer numerators in [0, divisor]: the domain of the exact path


def divide_exactly(g: GraphBuilder, num: str, den: str) -> str:
    """num / den, correctly rounded (IEEE), also in runtimes whose Div is not.

    OpenVINO and tract compute a float Div as num * (1 / den), which is often an
    ulp off, and an ulp in the normalised points changes the farthest points.
    Events are integers (pixels, microseconds), 0 <= num <= den < 2^24, so the
    quotient is built in integer arithmetic, which every runtime does exactly:
    the fraction's numerator is shifted left by k bits into [den / 2, den),
    long division in 6-bit digits gives 30 quotient bits, a sticky bit marks
    any remainder, and the 31-bit integer is cast to float32 (one rounding to
    nearest, the right one, as guard and sticky bits make it) and scaled by
    2^-(31 + k), exactly. int64, not int32: tract's simplifier never finishes on
    this chain in int32. Outside that domain (fractions, num > den) the plain
    Div is used.
    """
    f32, i64 = TensorProto.FLOAT, TensorProto.INT64
    zero, one = g.const(0.0, np.float32), g.const(1.0, np.float32)
    approx = g.op("Div", num, den)
    whole = g.op("Equal", g.op("Floor", num), num)
    valid = g.op("And", whole, g.op("And", g.op("LessOrEqual", num, den), g.op("GreaterOrEqual", num, zero)))
    den_ok = g.op(
        "And", g.op("Equal", g.op("Floor", den), den), g.op("Less", den, g.const(EXACT_LIMIT, np.float32))
    )
    valid = g.op("And", valid, den_ok)
    n = g.op("Cast", g.op("Where", valid, num, zero), to=i64)
    d = g.op("Cast", g.op("Where", den_ok, den, one), to=i64)
    unit = g.op("Div", n, d)  # 1 where num == den (the quotient is 1), else 0
    rest = g.op("Mod", n, d)  # the fraction's numerator, 0 <= rest < den
    # k from a logarithm, which may be an ulp off, then set right by two exact comparisons
    restf, denf = g.op("Cast", rest, to=f32), g.op("Cast", d, to=f32)
    powers = g.const([2.0**p for p in range(32)], np.float32)
    ratio = g.op("Div", denf, g.op("Max", restf, one))
    guess = g.op("Floor", g.op("Div", g.op("Log", ratio), g.const(np.log(2.0), np.float32)))
    k = g.op("Cast", g.op("Min", g.op("Max", guess, zero), g.const(24.0, np.float32)), to=i64)
    low = g.op("Less", g.op("Mul", restf, g.op("Gather", powers, g.op("Add", k, g.ints(1)))), denf)
    k = g.op("Add", k, g.op("Cast", low, to=i64))  # one more shift stays below den
    high = g.op("GreaterOrEqual", g.op("Mul", restf, g.op("Gather", powers, k)), denf)
    k = g.op("Sub", k, g.op("Cast", high, to=i64))  # this shift reaches den
    rest = g.op("Cast", g.op("Mul", restf, g.op("Gather", powers, k)), to=i64)  # in [den / 2, den), or 0
    base = g.const(1 << DIGIT, np.int64)
    mantissa = None
    for _ in range(5):  # Div and Mod: one path from each remainder to the next
        scaled = g.op("Mul", rest, base)
        digit, rest = g.op("Div", scaled, d), g.op("Mod", scaled, d)
        mantissa = digit if mantissa is None else g.op("Add", g.op("Mul", mantissa, base), digit)
    assert mantissa is not None
    sticky = g.op("Min", rest, g.const(1, np.int64))
    mantissa = g.op("Add", g.op("Mul", mantissa, g.const(2, np.int64)), sticky)  # 31 bits
    scales = g.const([2.0 ** -(5 * DIGIT + 1 + p) for p in range(25)], np.float32)
    fraction = g.op("Mul", g.op("Cast", mantissa, to=f32), g.op("Gather", scales, k))
    exact = g.op("Add", g.op("Cast", unit, to=f32), fraction)
    return g.op("Where", valid, exact, approx)


@dataclass
class Batch:
    """Shape facts of the batch, computed once from a [B, N] plane."""

    n: int
    windows: str  # [B, 1] int64: b
    offsets: str  # [B, 1] int64: b * N


def batch_facts(g: GraphBuilder, stacked: str, n: int) -> Batch:
    batch = g.op("Squeeze", g.op("Shape", stacked, start=1, end=2), g.ints(0))  # []
    windows = g.op("Unsqueeze", g.op("Range", g.const(0, np.int64), batch, g.const(1, np.int64)), g.ints(1))
    return Batch(n, windows, g.op("Mul", windows, g.const(n, np.int64)))


def farthest_point_rows(g: GraphBuilder, stacked: str, steps: int, b: Batch) -> tuple[str, str]:
    """FPS from point 0: order [B, steps] (int64) and the distance rows [steps, B, N] of its points.

    Row i holds the squared distances of the i-th chosen point to all N points.
    The coordinates are stacked as [3, B, N], so that one Sub and one Mul serve
    all three; a Split and two Adds then sum them in the fixed order
    ((dx^2 + dy^2) + dt^2). The chosen point's coordinates come from one Gather
    on the flat [3, B * N] view, at index + b * N. A step computes the row of
    the point chosen before it, then picks the next; the nearest distance
    starts at +inf, so the first step's Min is its row, exactly.
    """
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
    far = g.op("Expand", g.const(np.inf, np.float32), g.op("Shape", stacked, start=1))  # [B, N]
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


def nearest_in_index_order(g: GraphBuilder, distances: str, k: int) -> str:
    """The k smallest of each row of distances [rows, B, M], as their indices in ascending order.

    Ties go to the lower index (a stable sort's choice), also in a runtime whose TopK keeps another of
    two points tied at the kth distance (OpenVINO's choice among equal values depends on where they
    lie): TopK gives the k + 1 nearest, and the one dropped is the farthest of them, the higher index
    among the farthest if two are equally far. Exact in every runtime unless three or more points tie
    at the kth distance (then a runtime that breaks the TopK rule may keep another of them).
    """
    values, index = ascending(g, distances, k + 1, sort=False)  # [rows, B, k + 1]
    farthest = g.op("Equal", values, g.op("ReduceMax", values, g.ints(-1), keepdims=1))
    last = g.op("ReduceMax", g.op("Where", farthest, index, g.const(-1, np.int64)), g.ints(-1), keepdims=1)
    kept = g.op("Where", g.op("Equal", index, last), g.const(np.iinfo(np.int32).max, np.int64), index)
    return ascending(g, kept, k)[0]


WIDTH = 32  # nearest(): columns per block
NEAR = np.array([0, 1, -1, 2, -2])  # the blocks the bound comes from, offsets from the row's own block


def nearest(g: GraphBuilder, distances: str, centres: str, k: int, s: int, m: int) -> str:
    """nearest_in_index_order's answer, faster: distances [S, B, M] -> [S, B, k].

    TopK keeps a heap of the k best so far and pays for every value that enters it, and a row in time
    order falls towards its own point (column centres[b, s] of row s; centres [B, S]), so most values
    enter. So the row is first clamped: the kth smallest distance among the few blocks of columns
    nearest in time to the point is a bound at or above the row's kth, and every value above it is
    replaced by one number just above it. Values at or below the row's kth are unchanged and every
    other value stays above it, so the same points are chosen, ties included (the choice depends
    only on which values are below, at or above the kth), and TopK now pays for a few dozen values.
    """
    width = next((w for w in range(WIDTH, 0, -1) if m % w == 0 and k <= len(NEAR) * w <= m // 2), None)
    if width is None:  # a row too short (or of too few divisors) for a bound to save anything
        return nearest_in_index_order(g, distances, k)
    blocks = m // width
    own = g.op("Div", g.op("Transpose", centres, perm=[1, 0]), g.const(width, np.int64))  # [S, B]: own block
    steps = g.const((NEAR % blocks).reshape(-1, 1), np.int64)  # at least 2 x 5 blocks: all distinct
    where = g.op("Mod", g.op("Add", g.op("Unsqueeze", own, g.ints(2, 3)), steps), g.const(blocks, np.int64))
    split = g.op("Reshape", distances, g.ints(s, -1, blocks, width))
    near = g.op("GatherND", split, where, batch_dims=2)  # [S, B, 5, width]
    values, _ = ascending(g, g.op("Reshape", near, g.ints(s, -1, len(NEAR) * width)), k, sort=False)
    bound = g.op("ReduceMax", values, g.ints(-1), keepdims=1)  # [S, B, 1], at or above the row's kth
    # strictly above the bound: bound * (1 + 2^-22) rounds up by an ulp at least, and 1e-30 lifts a 0
    above = g.op("Add", g.op("Mul", bound, g.const(1 + 2.0**-22, np.float32)), g.const(1e-30, np.float32))
    return nearest_in_index_order(g, g.op("Min", distances, above), k)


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
    stacked = normalise(g, events, width, height)  # [3, B, N]
    points = g.op("Transpose", stacked, perm=[1, 2, 0])  # [B, N, 3]
    counts, n, k = config.centroids, config.num_points, config.k
    b = batch_facts(g, stacked, n)
    weighed = stacked  # the coordinates PEPNet samples in (weigh_time); the network scales its own input
    if config.t_scale != 1:
        weighed = g.op("Mul", stacked, g.const(np.array([1, 1, config.t_scale]).reshape(3, 1, 1), np.float32))
    order, rows = farthest_point_rows(g, weighed, counts[0], b)  # [B, S1], [S1, B, N]; row i: order[:, i]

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
        own = order if stage == 0 else prefix  # [B, S]: each row's own column
        near = nearest(g, distances, own, k, size, n if stage == 0 else counts[stage - 1])  # [S, B, K]
        samples.append((centroids, rows_in_time_order(g, near, sort, b, size, k)))
        previous_set, previous_sort = members, sort
    return points, samples
