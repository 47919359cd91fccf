"""The model-file contract: the graph's input and outputs, the metadata, its typed reader (no torch).

Everything a server or SDK must know about a model file travels inside the
file: one input, `INPUT` [B, N, 3] float32 (x px, y px, t us since the
window's first event), the outputs of `OUTPUTS` (name -> width of [B, width]
float32), and the ONNX `metadata_props` (string keys, string values;
structured values as JSON). The exporter writes and the server reads exactly
these; this module is their one definition.
"""

from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

from google.protobuf.message import Message
from pydantic import BaseModel, ConfigDict, Field

PREFIX = "pepnet."
INPUT = "events"
OUTPUTS = {"translation": 3, "euler": 3, "quaternion": 4}  # in the graph's order; name -> width


class ModelMetadata(BaseModel):
    model_config = ConfigDict(frozen=True)

    variant: str
    sensor_width: int = Field(gt=0)
    sensor_height: int = Field(gt=0)
    num_points: int = Field(gt=0, description="N: events per window after sampling")
    label_mean: list[float] = Field(min_length=6, max_length=6)
    label_std: list[float] = Field(min_length=6, max_length=6)
    training_data: dict = Field(default_factory=dict, description="what the weights were trained on")
    package_version: str
    git_commit: str = "unknown"
    config: dict = Field(default_factory=dict, description="the PEPNetConfig as a dict")
    scene: str = Field(
        "",
        description="the scene the weights were trained on, if one: the simulator's texture (shapes, poster)"
        " for simulated paths through one scene, else the one recorded sequence's name",
    )
    scene_seed: int | None = Field(
        None, description="the simulator's scene seed of a simulated scene (`pepnet simulate --scene-seed`)"
    )

    def to_props(self) -> dict[str, str]:
        """As ONNX metadata_props: one `pepnet.<field>` key per field, values JSON-encoded."""
        return {PREFIX + k: json.dumps(v) for k, v in self.model_dump().items()}

    @classmethod
    def from_props(cls, props: dict[str, str]) -> ModelMetadata:
        mine = {k[len(PREFIX) :]: json.loads(v) for k, v in props.items() if k.startswith(PREFIX)}
        return cls.model_validate(mine)


class MetadataError(ValueError):
    pass


def read_metadata(path: str | Path) -> ModelMetadata:
    """The metadata of an exported pepnet model file; a clear error for anything else."""
    path = Path(path)
    if not path.is_file():
        raise MetadataError(f"model: no such file {path}")
    return parse_metadata(path.read_bytes(), path)


def parse_metadata(data: bytes, path: str | Path) -> ModelMetadata:
    """The metadata of a model file already read into memory (`path` only names it in errors).

    Only the fields it needs are parsed (`_model_header`), with the protobuf runtime the server has
    anyway: the server needs no `onnx` package at run time."""
    from google.protobuf.message import DecodeError

    header: Any = _model_header()()  # a dynamic message: its fields are not known to mypy
    try:
        header.ParseFromString(data)
        if not header.ir_version or not header.HasField("graph"):
            raise DecodeError("no ir_version or graph")
    except DecodeError as err:
        raise MetadataError(f"model: {path} is not a readable ONNX file ({err})") from None
    props = {p.key: p.value for p in header.metadata_props}
    try:
        return ModelMetadata.from_props(props)
    except Exception as err:
        raise MetadataError(f"model: {path} carries no valid pepnet metadata ({err})") from None


@functools.cache
def _model_header() -> type[Message]:
    """The message class of the fields of onnx.ModelProto read here (numbers from onnx.proto); the
    parser skips the others, and `graph` stays bytes."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    f = descriptor_pb2.FieldDescriptorProto
    proto = descriptor_pb2.FileDescriptorProto(name="pepnet_onnx_header.proto", package="pepnet_onnx_header")
    entry = proto.message_type.add(name="StringStringEntryProto")
    entry.field.add(name="key", number=1, type=f.TYPE_STRING, label=f.LABEL_OPTIONAL)
    entry.field.add(name="value", number=2, type=f.TYPE_STRING, label=f.LABEL_OPTIONAL)
    model = proto.message_type.add(name="ModelProto")
    model.field.add(name="ir_version", number=1, type=f.TYPE_INT64, label=f.LABEL_OPTIONAL)
    model.field.add(name="graph", number=7, type=f.TYPE_BYTES, label=f.LABEL_OPTIONAL)
    model.field.add(
        name="metadata_props",
        number=14,
        type=f.TYPE_MESSAGE,
        label=f.LABEL_REPEATED,
        type_name=".pepnet_onnx_header.StringStringEntryProto",
    )
    pool = descriptor_pool.DescriptorPool()
    pool.Add(proto)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("pepnet_onnx_header.ModelProto"))
