"""The Triton repository's instances: KIND_CPU by default, KIND_GPU and onnxruntime's thread count on
request, read back with Triton's own ModelConfig message; bad settings write nothing."""

from __future__ import annotations

import pytest
from google.protobuf import text_format
from tritonclient.grpc import model_config_pb2
from typer.testing import CliRunner

from pepnet import BUNDLED_CHECKPOINT, BUNDLED_MODEL
from pepnet.cli import app
from pepnet.export import ExportError, write_triton_repo


def read_config(root) -> model_config_pb2.ModelConfig:
    return text_format.Parse((root / "config.pbtxt").read_text(), model_config_pb2.ModelConfig())


def test_the_default_is_one_cpu_instance_with_the_backends_threads(tmp_path):
    config = read_config(write_triton_repo(BUNDLED_MODEL, tmp_path))
    (group,) = config.instance_group
    assert group.kind == model_config_pb2.ModelInstanceGroup.KIND_CPU and group.count == 1
    assert not config.parameters  # onnxruntime's default pool: one thread per core


def test_gpu_instances_and_threads_are_written(tmp_path):
    config = read_config(write_triton_repo(BUNDLED_MODEL, tmp_path, 16, kind="gpu", instances=2, threads=4))
    (group,) = config.instance_group
    assert group.kind == model_config_pb2.ModelInstanceGroup.KIND_GPU and group.count == 2
    assert not group.gpus  # every GPU Triton sees
    assert config.parameters["intra_op_thread_count"].string_value == "4"
    assert config.max_batch_size == 16 and config.backend == "onnxruntime"


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"kind": "tpu"}, "kind: must be one of ['cpu', 'gpu'], got 'tpu'"),
        ({"instances": 0}, "instances: must be at least 1, got 0"),
        ({"threads": -1}, "threads: must be 0 (one per core) or more, got -1"),
    ],
)
def test_bad_instance_settings_are_refused_and_write_nothing(tmp_path, changes, message):
    with pytest.raises(ExportError) as err:
        write_triton_repo(BUNDLED_MODEL, tmp_path / "repo", **changes)
    assert str(err.value) == message
    assert not (tmp_path / "repo").exists()


def test_the_export_command_takes_the_instance_flags(tmp_path):
    repo = tmp_path / "repo"
    flags = ["--triton-kind", "gpu", "--triton-instances", "3", "--triton-threads", "2"]
    args = ["export", "--checkpoint", str(BUNDLED_CHECKPOINT), "--triton-repo", str(repo)]
    result = CliRunner().invoke(app, [*args, *flags])
    assert result.exit_code == 0, result.output
    config = read_config(repo / "pepnet")
    assert config.instance_group[0].kind == model_config_pb2.ModelInstanceGroup.KIND_GPU
    assert config.instance_group[0].count == 3
    assert config.parameters["intra_op_thread_count"].string_value == "2"

    bad = CliRunner().invoke(app, [*args[:-1], str(tmp_path / "other"), "--triton-kind", "tpu"])
    assert bad.exit_code != 0 and "kind: must be one of" in bad.output
    assert not (tmp_path / "other").exists()
