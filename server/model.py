"""The one onnxruntime session of the server and the checks that the file is a pepnet model.

The contract (export issue): input `events` float32 [B, N, 3] of (x px, y px,
t us since the window's first event), B dynamic; outputs `translation` [B, 3] m,
`euler` [B, 3] rad, `quaternion` [B, 4] (x, y, z, w); N, the sensor size and the
variant in the file's metadata (pepnet.export.metadata).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import onnxruntime as ort

from pepnet import BUNDLED_MODEL
from pepnet.export.metadata import INPUT, OUTPUTS, MetadataError, ModelMetadata, parse_metadata


class ModelError(RuntimeError):
    """A model file that is missing, corrupt or not a pepnet model; the message says which and why."""


@dataclass(frozen=True)
class Poses:
    """Model outputs for a batch: float32 [B, 3], [B, 4], [B, 3]."""

    translation: npt.NDArray[np.float32]
    quaternion: npt.NDArray[np.float32]
    euler: npt.NDArray[np.float32]


@dataclass(frozen=True)
class Result:
    """One window's pose (its row of a batch's Poses), and what it cost."""

    translation: npt.NDArray[np.float32]  # [3]
    quaternion: npt.NDArray[np.float32]  # [4]
    euler: npt.NDArray[np.float32]  # [3]
    queue_s: float
    compute_s: float
    batch_size: int


def output_tensors(results: Sequence[Result]) -> dict[str, npt.NDArray[np.float32]]:
    """The windows' poses as the model's outputs [B, width], in the model-file contract's order (the
    order that the inference protocol's model metadata lists)."""
    return {name: np.stack([getattr(r, name) for r in results]) for name in OUTPUTS}


def inspect(path: Path) -> tuple[ModelMetadata, str]:
    """The metadata and sha256 of a model file; fast, so that start-up fails before opening any port."""
    if path == BUNDLED_MODEL and not path.is_file():
        raise ModelError(
            f"model: the bundled model {path} is missing from this installation; "
            "serve another with --model PATH (or PEPNET_MODEL), e.g. one written by `pepnet export`"
        )
    if not path.is_file():
        raise ModelError(f"model: no such file {path}")
    data = path.read_bytes()  # once, for both the metadata and the digest
    try:
        metadata = parse_metadata(data, path)
    except MetadataError as err:
        raise ModelError(str(err)) from None
    return metadata, hashlib.sha256(data).hexdigest()


class PoseModel:
    """An onnxruntime session over a pepnet model file, checked against the contract."""

    def __init__(
        self,
        path: Path,
        metadata: ModelMetadata,
        intra_op_threads: int = 0,
        inter_op_threads: int = 1,
        providers: Sequence[str] = ("CPUExecutionProvider",),
    ):
        self.path, self.metadata = path, metadata
        ort.disable_telemetry_events()  # also where onnxruntime started before pepnet.server (__init__)
        options = ort.SessionOptions()
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.intra_op_num_threads = intra_op_threads
        options.inter_op_num_threads = inter_op_threads
        # no memory pattern: with a dynamic batch size onnxruntime plans one more block of memory
        # for each batch shape it has run twice, and its arena keeps them all (tested: a second
        # batch of 32 windows of 1024 events took the RSS from 275 to 456 MiB); the warm-up's
        # biggest batch sizes the arena
        options.enable_mem_pattern = False
        options.log_severity_level = 3  # onnxruntime's own warnings would break the JSON logs
        try:
            self.session = ort.InferenceSession(str(path), options, providers=list(providers))
        except Exception as err:
            raise ModelError(f"model: onnxruntime cannot load {path} ({err})") from None
        # a provider that fails to start (no GPU, no CUDA libraries) is dropped with a warning only
        started = self.session.get_providers()
        for i, name in enumerate(providers):
            if name not in started:
                raise ModelError(
                    f"providers: onnxruntime could not start {name} for {path} (started: "
                    f"{', '.join(started)}; for CUDA: no GPU, or a CUDA or cuDNN library missing), "
                    f"got {name!r} at index {i}"
                )
        self._check_contract()

    @property
    def num_points(self) -> int:
        return self.metadata.num_points

    def _check_contract(self) -> None:
        n = self.num_points
        inputs = self.session.get_inputs()
        if [i.name for i in inputs] != [INPUT]:
            raise ModelError(
                f"model: {self.path} must have one input {INPUT!r}, has {[i.name for i in inputs]}"
            )
        shape = inputs[0].shape
        if inputs[0].type != "tensor(float)" or len(shape) != 3 or shape[1:] != [n, 3]:
            raise ModelError(
                f"model: input {INPUT!r} of {self.path} must be float32 [B, {n}, 3] "
                f"(N from the metadata), is {inputs[0].type} {shape}"
            )
        outputs = {o.name: o.shape for o in self.session.get_outputs()}
        for name, width in OUTPUTS.items():
            if name not in outputs or outputs[name][1:] != [width]:
                raise ModelError(f"model: {self.path} needs an output {name!r} [B, {width}], has {outputs}")

    def run(self, events: npt.NDArray[np.float32]) -> Poses:
        """events float32 [B, N, 3] -> the poses of the B windows."""
        out = dict(zip(OUTPUTS, self.session.run(list(OUTPUTS), {INPUT: events}), strict=True))
        return Poses(out["translation"], out["quaternion"], out["euler"])  # by name, not by order

    def warm_up(self, max_batch: int) -> None:
        """Run the batch sizes the server will use first, so that the first client does not pay for it."""
        n, md = self.num_points, self.metadata
        i = np.arange(n)
        window = np.stack([i % md.sensor_width, (i * 7) % md.sensor_height, i * 10], axis=1).astype(
            np.float32
        )
        for b in sorted({1, max_batch}):
            poses = self.run(np.repeat(window[None], b, axis=0))
            if not np.isfinite(poses.translation).all():
                raise ModelError(f"model: {self.path} gives non-finite poses on a warm-up window")
