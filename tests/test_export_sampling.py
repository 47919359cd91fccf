"""One FPS serves every stage: the prefix property, for our index sorting, on real and tricky windows;
and the export's clamped KNN chooses what a plain TopK chooses."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch
from onnx import TensorProto, helper
from support import random_windows, real_windows, with_duplicates

from pepnet.export.onnx_export import OPSET
from pepnet.export.sampling_graph import GraphBuilder, nearest, nearest_in_index_order
from pepnet.model.config import get_config
from pepnet.model.sampling import farthest_point_order, farthest_point_sample, gather_points, nested_centroids

COUNTS = get_config("pepnet").centroids  # (512, 256, 128)


def stagewise(xyz: torch.Tensor, counts: tuple[int, ...]) -> list[torch.Tensor]:
    """The textbook way: a separate FPS on each stage's (sorted) centroids."""
    out = []
    for c in counts:
        idx = farthest_point_sample(xyz, c)
        out.append(idx)
        xyz = gather_points(xyz, idx)
    return out


def windows() -> torch.Tensor:
    pts = [real_windows(4), random_windows(4, seed=7), with_duplicates(random_windows(4, seed=8))]  # ties
    return torch.cat([torch.from_numpy(p) for p in pts])


def test_fps_on_its_own_selection_is_a_prefix_of_the_longer_run():
    xyz = windows()
    order = farthest_point_order(xyz, COUNTS[0])
    subset = order.sort(dim=1).values  # stage 1's centroids, in time order
    inner = farthest_point_order(gather_points(xyz, subset), COUNTS[1])  # indices into subset
    torch.testing.assert_close(subset.gather(1, inner), order[:, : COUNTS[1]], rtol=0, atol=0)


def test_nested_centroids_equal_a_separate_fps_per_stage():
    xyz = windows()
    for got, want in zip(nested_centroids(xyz, COUNTS), stagewise(xyz, COUNTS), strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=0)


def knn_session(k: int, s: int, m: int, clamped: bool) -> ort.InferenceSession:
    """The export's KNN selection alone: distances [S, B, M] and each row's own column [B, S] in."""
    g = GraphBuilder(prefix="knn/")
    out = nearest(g, "d", "own", k, s, m) if clamped else nearest_in_index_order(g, "d", k)
    graph = helper.make_graph(
        g.nodes,
        "knn",
        [
            helper.make_tensor_value_info("d", TensorProto.FLOAT, [s, None, m]),
            helper.make_tensor_value_info("own", TensorProto.INT64, [None, s]),
        ],
        [helper.make_tensor_value_info(out, TensorProto.INT64, None)],
        initializer=g.initializers,
    )
    return ort.InferenceSession(
        helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)]).SerializeToString()
    )


def test_the_clamped_knn_chooses_what_the_plain_topk_chooses_at_every_tie():
    """nearest() clamps each row above a bound before its TopK: the same points must come out, also
    when dozens of distances tie at the kth (a handful of distinct values), when the bound is 0
    (duplicated events), when every distance is equal, and for rows whose own block is at either end."""
    rng = np.random.default_rng(3)
    k = 24
    for s, m in ((512, 1024), (256, 512), (128, 256)):
        d = rng.integers(0, 6, size=(s, 8, m)).astype(np.float32) / 4  # [S, B, M], heavy ties
        d[:, 1] = rng.random((s, m), dtype=np.float32)  # distinct distances
        d[:, 2] = 0.5  # all equal
        d[:, 3, : m // 2] = 0.0  # half the row at distance 0: the bound is 0
        d[:, 4] *= np.float32(1e-30)  # distances near the bottom of float32's range
        own = rng.integers(0, m, size=(8, s))
        own[5] = np.where(np.arange(s) % 2 == 0, 0, m - 1)  # the first and the last block
        # rising with the distance in time from the row's own column, as real rows do: the near blocks
        # hold the nearest, so the bound is the row's kth itself (and every distance ties in a pair)
        gap = np.abs(np.arange(m)[None, None, :] - own[6:].T[:, :, None]).astype(np.float32)  # [S, 2, M]
        d[:, 6:] = gap / m
        d[:, 7] += np.float32(1e-3) * rng.integers(0, 2, size=(s, m))  # and a few dozen at each value
        feeds = {"d": d, "own": own}
        plain, clamped = knn_session(k, s, m, False), knn_session(k, s, m, True)
        np.testing.assert_array_equal(clamped.run(None, feeds)[0], plain.run(None, feeds)[0])
