"""A model repository that NVIDIA Triton Inference Server (or KServe) serves as is.

    DIR/pepnet/config.pbtxt      onnxruntime backend, batching, inputs and outputs, instances
    DIR/pepnet/1/model.onnx      the exported model

The config is derived from the ONNX file's own inputs and outputs (names,
element types, dims after the batch axis), so the two cannot disagree. The
instance group puts the model on the CPU (default) or on every GPU (KIND_GPU:
the onnxruntime backend's CUDA provider, which leaves the nodes it has no
kernel for on the CPU); the thread count is onnxruntime's intra-op pool of
each instance, worth setting when several CPU instances share the cores.
"""

from __future__ import annotations

from pathlib import Path

import onnx

from pepnet.export.atomic import ExportError, write_atomic

MODEL_NAME = "pepnet"
KINDS = {"cpu": "KIND_CPU", "gpu": "KIND_GPU"}  # instance_group kind, by the name the command takes

# ONNX element type -> Triton's DataType enum name (model_config.proto).
TRITON_TYPES = {
    onnx.TensorProto.FLOAT: "TYPE_FP32",
    onnx.TensorProto.FLOAT16: "TYPE_FP16",
    onnx.TensorProto.INT64: "TYPE_INT64",
    onnx.TensorProto.INT32: "TYPE_INT32",
}


def _tensors(values, section: str) -> str:
    entries = []
    for v in values:
        t = v.type.tensor_type
        dims = [d.dim_value if d.HasField("dim_value") else -1 for d in t.shape.dim[1:]]  # after batch
        entries.append(
            "  {\n"
            f'    name: "{v.name}"\n'
            f"    data_type: {TRITON_TYPES[t.elem_type]}\n"
            f"    dims: [ {', '.join(str(d) for d in dims)} ]\n"
            "  }"
        )
    return f"{section} [\n" + ",\n".join(entries) + "\n]\n"


def triton_config(
    model: onnx.ModelProto,
    max_batch_size: int = 32,
    queue_delay_us: int = 500,
    kind: str = "cpu",
    instances: int = 1,
    threads: int | None = None,
) -> str:
    """config.pbtxt text for an exported model (batch axis first, dynamic): `instances` copies of the
    model on the CPU or on each GPU (kind), each with `threads` onnxruntime intra-op threads (None:
    the backend's default, one per core)."""
    if max_batch_size < 1:
        raise ExportError(f"max_batch_size: must be at least 1, got {max_batch_size}")
    if kind not in KINDS:
        raise ExportError(f"kind: must be one of {list(KINDS)}, got {kind!r}")
    if instances < 1:
        raise ExportError(f"instances: must be at least 1, got {instances}")
    if threads is not None and threads < 0:
        raise ExportError(f"threads: must be 0 (one per core) or more, got {threads}")
    parameters = (
        f'parameters {{ key: "intra_op_thread_count" value: {{ string_value: "{threads}" }} }}\n'
        if threads is not None
        else ""
    )
    return (
        f'name: "{MODEL_NAME}"\n'
        'backend: "onnxruntime"\n'
        f"max_batch_size: {max_batch_size}\n"
        + _tensors(model.graph.input, "input")
        + _tensors(model.graph.output, "output")
        + "dynamic_batching {\n"
        f"  preferred_batch_size: [ {max_batch_size} ]\n"
        f"  max_queue_delay_microseconds: {queue_delay_us}\n"
        "}\n"
        + f"instance_group [\n  {{\n    kind: {KINDS[kind]}\n    count: {instances}\n  }}\n]\n"
        + parameters
    )


def write_triton_repo(
    model_file: str | Path,
    repo: str | Path,
    max_batch_size: int = 32,
    kind: str = "cpu",
    instances: int = 1,
    threads: int | None = None,
) -> Path:
    """Copy an exported model into a Triton repository at repo (triton_config's settings); returns
    DIR/pepnet."""
    model_file, root = Path(model_file), Path(repo) / MODEL_NAME
    try:
        data = model_file.read_bytes()
        model = onnx.load_from_string(data)
    except Exception as err:  # a missing file, or bytes that are no ONNX model
        raise ExportError(f"model: cannot read {model_file} as ONNX ({err})") from None
    # first, so that a bad model or setting writes nothing
    text = triton_config(model, max_batch_size, kind=kind, instances=instances, threads=threads)
    write_atomic(root / "1" / "model.onnx", data, what="triton-repo")
    write_atomic(root / "config.pbtxt", text.encode(), what="triton-repo")
    return root
