"""`pepnet serve` as a real process: SIGTERM during a stream loses no accepted window, the server
runs without torch, and a missing, corrupt or incompatible model fails start-up with a clear message."""

from __future__ import annotations

import contextlib
import json
import signal
import socket
import subprocess
import sys
import textwrap
import time

import grpc
import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper
from server_support import real_windows, serve_process, tiny_model, window_message

from pepnet.export.metadata import ModelMetadata, read_metadata
from pepnet.export.onnx_export import OPSET
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc


def test_sigterm_during_a_stream_answers_every_window_read():
    server = serve_process(
        "--model", str(tiny_model()), env={"PEPNET_MAX_BATCH": "8", "PEPNET_GRACE_PERIOD_S": "30"}
    )
    try:
        ports = server.wait_for("listening")
        server.wait_for("ready")
        windows = real_windows()

        def requests():
            for i in range(5000):  # far more than get through before the signal
                yield pb.StreamPosesRequest(window=window_message(windows[i % len(windows)], seq=i))

        with grpc.insecure_channel(f"127.0.0.1:{ports['grpc_port']}") as ch:
            stub = pb_grpc.PoseServiceStub(ch)
            assert stub.GetModelInfo(pb.GetModelInfoRequest()).max_batch == 8  # PEPNET_* reached the server
            call = stub.StreamPoses(requests(), timeout=120)
            seqs = []
            with pytest.raises(grpc.RpcError) as err:
                for answer in call:
                    assert answer.WhichOneof("result") == "pose", answer
                    seqs.append(answer.pose.seq)
                    if len(seqs) == 40:
                        server.proc.send_signal(signal.SIGTERM)
        assert err.value.code() == grpc.StatusCode.UNAVAILABLE and "shutting down" in err.value.details()
        assert server.proc.wait(60) == 0
        (closed,) = [line for line in server.logs("request") if line["route"] == "StreamPoses"]
        assert seqs == list(range(len(seqs)))  # in order, no gap
        assert closed["status"] == "UNAVAILABLE"
        assert closed["windows_read"] == closed["windows"] == len(seqs) >= 40
        assert [line["state"] for line in server.logs("state")] == ["ready", "draining", "stopped"]
    finally:
        server.close()


NO_TORCH = textwrap.dedent(
    """
    import asyncio, sys
    sys.modules["torch"] = None  # any `import torch` now raises ImportError
    import httpx, numpy as np
    from pepnet.server.runner import PoseServer
    from pepnet.server.settings import ServerSettings

    async def main():
        server = PoseServer(ServerSettings(model=sys.argv[1], http_port=0, grpc_port=0, intra_op_threads=1))
        await server.start()
        await server.load()
        t = np.arange(1025) * 10
        body = {"t": t.tolist(), "x": (t % 240).tolist(), "y": (t % 180).tolist()}
        async with httpx.AsyncClient() as client:
            r = await client.post(f"http://127.0.0.1:{server.http_port}/v1/poses", json=body)
        await server.drain()
        print(r.status_code, len(r.json()["poses"]))

    asyncio.run(main())
    """
)


def test_the_server_runs_without_torch():
    out = subprocess.run([sys.executable, "-c", NO_TORCH, str(tiny_model())], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["200", "1"]


def _incompatible(path):
    """A valid ONNX file with pepnet metadata whose input is not `events` [B, N, 3]."""
    x = helper.make_tensor_value_info("points", TensorProto.FLOAT, ["B", 7])
    y = helper.make_tensor_value_info("translation", TensorProto.FLOAT, ["B", 7])
    model = helper.make_model(
        helper.make_graph([helper.make_node("Identity", ["points"], ["translation"])], "g", [x], [y]),
        opset_imports=[helper.make_opsetid("", OPSET)],  # not onnx's newest: onnxruntime may not load it yet
    )
    props = read_metadata(tiny_model()).to_props()
    model.metadata_props.extend(onnx.StringStringEntryProto(key=k, value=v) for k, v in props.items())
    onnx.save(model, path)
    assert isinstance(read_metadata(path), ModelMetadata)
    return path


def _bad_model(kind, folder):
    path = folder / f"{kind}.onnx"
    if kind == "corrupt":
        path.write_bytes(np.random.default_rng(0).bytes(4096))
    elif kind == "no metadata":
        onnx.save(
            helper.make_model(
                helper.make_graph([], "g", [], []), opset_imports=[helper.make_opsetid("", OPSET)]
            ),
            path,
        )
    elif kind == "incompatible":
        _incompatible(path)
    return path


@pytest.mark.parametrize(
    ("kind", "message"),
    [
        ("missing", "no such file"),
        ("corrupt", "not a readable ONNX file"),
        ("no metadata", "carries no valid pepnet metadata"),
        ("incompatible", "must have one input 'events'"),
    ],
)
def test_a_bad_model_fails_start_up_clearly(tmp_path, kind, message):
    path = _bad_model(kind, tmp_path)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pepnet",
            "serve",
            "--model",
            str(path),
            "--http-port",
            "0",
            "--grpc-port",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert message in out.stderr and str(path) in out.stderr


def test_a_bad_setting_fails_clearly():
    out = subprocess.run(
        [sys.executable, "-m", "pepnet", "serve", "--model", str(tiny_model())],
        capture_output=True,
        text=True,
        timeout=60,
        env={"PEPNET_MAX_BATCH": "lots", "PATH": ""},
    )
    assert out.returncode == 2 and "max_batch" in out.stdout + out.stderr


@pytest.mark.parametrize("door", ["http", "grpc"])
def test_a_port_in_use_is_one_clear_line_and_exit_3(door):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = str(taken.getsockname()[1])
        ports = {
            "http": ["--http-port", port, "--grpc-port", "0"],
            "grpc": ["--http-port", "0", "--grpc-port", port],
        }
        out = subprocess.run(
            [sys.executable, "-m", "pepnet", "serve", "--model", str(tiny_model()), *ports[door]],
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert out.returncode == 3, out.stderr
    lines = [json.loads(line) for line in out.stderr.splitlines()]  # JSON lines only
    errors = [line for line in lines if line["level"] == "error"]
    assert len(errors) == 1 and errors[0]["msg"] == "cannot serve", lines
    assert f"{door}: cannot listen on 127.0.0.1:{port}" in errors[0]["error"]


def test_logs_stay_json_lines_when_clients_cancel_and_time_out():
    server = serve_process("--model", str(tiny_model()), env={"PEPNET_MAX_QUEUE_DELAY_US": "50000"})
    try:
        grpc_port = server.wait_for("ready") and server.wait_for("listening")["grpc_port"]
        window = window_message(real_windows()[0])
        with grpc.insecure_channel(f"127.0.0.1:{grpc_port}") as ch:
            stub = pb_grpc.PoseServiceStub(ch)
            for i in range(30):
                future = stub.Predict.future(
                    pb.PredictRequest(windows=[window] * 4), timeout=0.005 * (i % 5 + 1)
                )
                if i % 3 == 0:
                    future.cancel()
                with contextlib.suppress(grpc.RpcError, grpc.FutureCancelledError):
                    future.result()
                stream = stub.StreamPoses(iter([pb.StreamPosesRequest(window=window)] * 3), timeout=0.02)
                with contextlib.suppress(grpc.RpcError):
                    next(stream)
                    stream.cancel()
            stub.GetModelInfo(pb.GetModelInfoRequest())  # still serving
        time.sleep(1)
    finally:
        server.proc.send_signal(signal.SIGTERM)
        server.proc.wait(30)
        server.close()
    raw = [line for line in server.lines if set(line) == {"msg"}]  # what did not parse as JSON
    assert raw == []
    assert not [line for line in server.lines if "never retrieved" in json.dumps(line)]


def test_serve_help_reads_every_default_from_the_settings():
    import typer

    from pepnet.cli import app
    from pepnet.server.settings import ServerSettings

    serve = typer.main.get_command(app).commands["serve"]  # type: ignore[attr-defined]
    helps = {p.name: p.help for p in serve.params}
    flags = {"threads": "intra_op_threads"}
    for flag in ("host", "http_port", "grpc_port", "max_batch", "max_queue_delay_us", "threads", "log_level"):
        name = flags.get(flag, flag)
        field = ServerSettings.model_fields[name]
        assert helps[flag] == f"{field.description} (default: {field.default}; PEPNET_{name.upper()})"
