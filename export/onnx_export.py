"""Checkpoint -> one self-contained ONNX file: events in, physical pose out.

The graph is two parts joined into one: the front end (normalisation, FPS,
KNN; export/sampling_graph.py, written as ONNX nodes) and the network on
those indices (PyTorch's exporter on PEPNet.forward_sampled), followed by the
de-standardisation of the outputs and the Euler-to-quaternion conversion.
Only default-domain operators at one opset; the file carries its metadata
(pepnet.export.metadata) and is written to a temporary file, then renamed.
"""

from __future__ import annotations

import io
import subprocess
import warnings
from pathlib import Path

import onnx
import torch
from onnx import TensorProto, helper
from torch import nn

import pepnet
from pepnet.export.atomic import ExportError, write_atomic
from pepnet.export.metadata import INPUT, OUTPUTS, ModelMetadata
from pepnet.export.rewrites import export_copy
from pepnet.export.sampling_graph import GraphBuilder, sampling_graph
from pepnet.model.checkpoint import Checkpoint
from pepnet.model.config import PEPNetConfig
from pepnet.model.pepnet import PEPNet

OPSET = 18


def euler_to_quaternion(euler: torch.Tensor) -> torch.Tensor:
    """Extrinsic 'xyz' Euler angles [B, 3] (scipy's from_euler('xyz')) -> unit quaternion [B, 4] (x, y, z, w).

    R = Rz(c) Ry(b) Rx(a), so q = qz * qy * qx; the sign is chosen with w >= 0.
    """
    half = euler / 2
    c, s = half.cos(), half.sin()
    cx, cy, cz = c.unbind(-1)
    sx, sy, sz = s.unbind(-1)
    q = torch.stack(
        [
            sx * cy * cz - cx * sy * sz,
            cx * sy * cz + sx * cy * sz,
            cx * cy * sz - sx * sy * cz,
            cx * cy * cz + sx * sy * sz,
        ],
        dim=-1,
    )
    q = torch.where(q[:, 3:] < 0, -q, q)
    return q / q.norm(dim=-1, keepdim=True)


class PhysicalPose(nn.Module):
    """PEPNet on given indices, outputs in metres and radians: the part that PyTorch exports."""

    def __init__(self, model: PEPNet, mean: list[float], std: list[float]):
        super().__init__()
        self.model = model.eval()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32))

    def forward(self, points: torch.Tensor, *indices: torch.Tensor) -> tuple[torch.Tensor, ...]:
        samples = list(zip(indices[0::2], indices[1::2], strict=True))
        pose, _ = self.model.forward_sampled(points, samples)  # [B, 6] standardised
        pose = pose * self.std + self.mean
        euler = pose[:, 3:]
        return pose[:, :3], euler, euler_to_quaternion(euler)


def index_names(stages: int) -> list[str]:
    return [f"{kind}{s + 1}" for s in range(stages) for kind in ("centroids", "neighbours")]


def _network_graph(ckpt: Checkpoint, model: PEPNet) -> onnx.ModelProto:
    """The network part, from PyTorch's exporter: inputs points and the indices, outputs the pose."""
    cfg = model.config
    module = PhysicalPose(export_copy(model), ckpt.label_stats.mean, ckpt.label_stats.std)
    points = torch.rand(2, cfg.num_points, 3)
    with torch.no_grad():
        samples = model.sample(points)
    example = (points, *[t for pair in samples for t in pair])
    names = ["points", *index_names(len(samples))]
    buffer = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        torch.onnx.export(
            module,
            example,
            buffer,
            input_names=names,
            output_names=list(OUTPUTS),
            dynamic_axes={name: {0: "batch"} for name in [*names, *OUTPUTS]},
            opset_version=OPSET,
            dynamo=False,
        )
    return onnx.load_from_string(buffer.getvalue())


def build_model(ckpt: Checkpoint, *, debug_indices: bool = False) -> onnx.ModelProto:
    """The whole graph: events [B, N, 3] -> translation, euler, quaternion (and the indices if debug)."""
    cfg = ckpt.pepnet_config
    try:
        model = ckpt.build_pepnet().eval()
    except RuntimeError as err:
        raise ExportError(f"checkpoint: its weights do not fit variant {cfg.name!r} ({err})") from None
    net = _network_graph(ckpt, model)

    g = GraphBuilder(prefix="sampling/")
    points, samples = sampling_graph(g, INPUT, cfg)
    # Rename the front end's outputs to the network's input names, then join the two.
    produced = dict(zip(["points", *index_names(len(samples))], [points, *sum(samples, ())], strict=True))
    renames = {v: k for k, v in produced.items()}
    for node in g.nodes:
        node.output[:] = [renames.get(o, o) for o in node.output]
        node.input[:] = [renames.get(i, i) for i in node.input]

    graph = net.graph
    nodes = [*g.nodes, *graph.node]
    del graph.node[:]
    graph.node.extend(nodes)
    graph.initializer.extend(g.initializers)
    del graph.input[:]
    graph.input.append(helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", cfg.num_points, 3]))
    if debug_indices:
        for name in produced:
            if name != "points":
                graph.output.append(helper.make_tensor_value_info(name, TensorProto.INT64, None))
    graph.name = f"pepnet-{cfg.name}"
    net.producer_name = "pepnet"
    net.producer_version = pepnet.__version__
    inferred = onnx.shape_inference.infer_shapes(net, check_type=True, strict_mode=True, data_prop=True)
    return without_inner_shapes(inferred)


def without_inner_shapes(model: onnx.ModelProto) -> onnx.ModelProto:
    """Shape inference checks the graph and types its outputs; the intermediate shapes it adds are dropped.

    The subgraphs' inputs and outputs keep their rank but no dimension (onnxruntime 1.19 wants a shape
    there), so that a runtime given a fixed batch (tract) finds no "batch" or "unk__" to contradict.
    """
    del model.graph.value_info[:]
    for node in model.graph.node:
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                del attr.g.value_info[:]
                for value in [*attr.g.input, *attr.g.output]:
                    for dim in value.type.tensor_type.shape.dim:
                        dim.Clear()
    return model


def sampling_model(config: PEPNetConfig) -> onnx.ModelProto:
    """The front end alone (events -> points and indices): what the benchmark times as FPS/KNN."""
    g = GraphBuilder(prefix="sampling/")
    points, samples = sampling_graph(g, INPUT, config)
    outputs = [points, *sum(samples, ())]
    graph = helper.make_graph(
        g.nodes,
        f"pepnet-{config.name}-sampling",
        [helper.make_tensor_value_info(INPUT, TensorProto.FLOAT, ["batch", config.num_points, 3])],
        [
            helper.make_tensor_value_info(o, TensorProto.FLOAT if i == 0 else TensorProto.INT64, None)
            for i, o in enumerate(outputs)
        ],
        initializer=g.initializers,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    return without_inner_shapes(onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True))


def git_commit() -> str:
    """The commit of the source tree this package runs from, or 'unknown'."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).parent,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def metadata(ckpt: Checkpoint, commit: str | None) -> ModelMetadata:
    cfg = ckpt.pepnet_config
    return ModelMetadata(
        variant=cfg.name,
        sensor_width=cfg.sensor[0],
        sensor_height=cfg.sensor[1],
        num_points=cfg.num_points,
        label_mean=list(ckpt.label_stats.mean),
        label_std=list(ckpt.label_stats.std),
        training_data=ckpt.data_summary,
        package_version=pepnet.__version__,
        git_commit=commit if commit is not None else git_commit(),
        config=cfg.to_dict(),
        **scene(ckpt.data_summary),
    )


def scene(data_summary: dict) -> dict:
    """The scene a scene-specific model was trained on: a simulated scene by the simulator's texture
    and scene seed (any number of paths through it), else the one recorded sequence (the paper's
    protocol); "" for several sequences of different scenes."""
    simulated = data_summary.get("scene")
    if simulated:
        return {"scene": simulated["texture"], "scene_seed": simulated["scene_seed"]}
    sequences = data_summary.get("sequences", [])
    if len(sequences) != 1:
        return {"scene": ""}
    return {"scene": str(sequences[0]["name"] if isinstance(sequences[0], dict) else sequences[0])}


def export_onnx(
    ckpt: Checkpoint,
    out: str | Path,
    *,
    git_commit: str | None = None,
    variant: str | None = None,
    debug_indices: bool = False,
) -> Path:
    """Export a checkpoint to one ONNX file at out; returns its path.

    variant, if given, must be the checkpoint's (a guard against exporting
    the wrong file). debug_indices adds the FPS/KNN indices as outputs
    (centroids1, neighbours1, ...), for parity tests.
    """
    out = Path(out)
    if variant is not None and variant != ckpt.config.name:
        raise ExportError(f"checkpoint: holds variant {ckpt.config.name!r}, not the requested {variant!r}")
    model = build_model(ckpt, debug_indices=debug_indices)
    for key, value in metadata(ckpt, git_commit).to_props().items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model, full_check=True)
    write_atomic(out, model.SerializeToString())
    return out
