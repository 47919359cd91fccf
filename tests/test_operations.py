"""Operations against real servers: the logs are JSON lines whatever happens (warnings, Ctrl-C to
the process group, shutdown, bad settings), IPv6 and dual-stack on both doors, onnxruntime's
telemetry off, one rule for two Authorization values on both doors, and the health check follows
the server it was started for outside a container."""

from __future__ import annotations

import json
import os
import runpy
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import grpc
import httpx
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from server_support import ServerThread, real_windows, serve_process, tiny_model, window_json, window_message

from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "ops-token"
W = real_windows()[0]
CI_MARKERS = ("CI", "GITHUB_ACTIONS", "TF_BUILD")  # onnxruntime collects nothing where these are set


def free_port(family: socket.AddressFamily = socket.AF_INET) -> int:
    with socket.socket(family) as s:
        s.bind(("::" if family == socket.AF_INET6 else "", 0))
        return s.getsockname()[1]


class Served:
    """`pepnet serve` in a process group of its own (so that a test can Ctrl-C the whole group, as
    a terminal does), every stderr line kept."""

    def __init__(self, *args: str, env: dict[str, str] | None = None):
        cmd = [sys.executable, "-m", "pepnet", "serve", "--model", str(tiny_model()), *args]
        base = {
            **os.environ,
            "PEPNET_INTRA_OP_THREADS": "1",
            "PEPNET_HTTP_PORT": "0",
            "PEPNET_GRPC_PORT": "0",
        }
        self.proc = subprocess.Popen(
            cmd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env={**base, **(env or {})},
            start_new_session=True,
        )
        self.lines: list[str] = []
        assert self.proc.stderr is not None
        self._reader = threading.Thread(target=lambda: self.lines.extend(self.proc.stderr), daemon=True)
        self._reader.start()

    def wait_for(self, msg: str, timeout: float = 120) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if line.startswith("{") and json.loads(line).get("msg") == msg:
                    return json.loads(line)
            assert self.proc.poll() is None, "".join(self.lines[-10:])
            time.sleep(0.05)
        raise AssertionError(f"no {msg!r} line: {''.join(self.lines[-10:])}")

    def end(
        self, sig: signal.Signals | None = signal.SIGTERM, group: bool = False
    ) -> tuple[int, str, list[str]]:
        """Signal the server (None: let it exit by itself); its exit status, stdout and log lines."""
        if sig is not None and self.proc.poll() is None:
            os.killpg(self.proc.pid, sig) if group else self.proc.send_signal(sig)
        stdout = self.proc.stdout.read() if self.proc.stdout else ""
        code = self.proc.wait(60)
        self._reader.join(10)
        return code, stdout, self.lines


def not_json(lines: list[str]) -> list[str]:
    bad = []
    for line in lines:
        try:
            json.loads(line)
        except ValueError:
            bad.append(line)
    return bad


def test_the_logs_are_json_lines_through_warnings_ctrl_c_and_shutdown():
    server = Served(env={"PEPNET_PARSE_OFFLOAD_BYTES": "1024"})  # JSON bodies to the parser process
    try:
        ports = server.wait_for("listening")
        server.wait_for("ready")
        url = f"http://127.0.0.1:{ports['http_port']}"
        data = [1e39] * (1024 * 3)
        tensor = {"name": "events", "datatype": "FP32", "shape": [1, 1024, 3], "data": data}
        r = httpx.post(f"{url}/v2/models/pepnet/infer", json={"inputs": [tensor]}, timeout=30)
        assert r.status_code == 400 and "FP32 range" in r.json()["error"]
        assert httpx.post(f"{url}/v1/poses", json=[window_json(W)] * 2, timeout=30).status_code == 200
    finally:
        code, stdout, lines = server.end(signal.SIGINT, group=True)  # Ctrl-C in a terminal
    assert code == 0 and stdout == ""
    assert not_json(lines) == [], "".join(not_json(lines)[:5])
    assert json.loads(lines[-1])["msg"] == "stopped"


@pytest.mark.parametrize(
    ("args", "env", "error"),
    [
        (["--max-batch", "0"], {}, "max_batch: Input should be greater than or equal to 1 (flag --max-batch"),
        ([], {"PEPNET_MAX_BATCH": "abc"}, "max_batch: Input should be a valid integer"),
        (
            ["--http-port", "18123", "--grpc-port", "18123"],
            {},
            "http_port and grpc_port: the doors need a port each",
        ),
    ],
)
def test_a_bad_setting_is_one_json_line_on_stderr(args, env, error):
    code, stdout, lines = Served(*args, env=env).end(None)
    assert code == 2 and stdout == ""
    assert len(lines) == 1, lines
    line = json.loads(lines[0])
    assert line["msg"] == "cannot serve" and line["level"] == "error" and line["error"].startswith(error)


@pytest.mark.parametrize("host", ["::1", "::"])
def test_ipv6_and_dual_stack_on_both_doors(host, tmp_path):
    http, grpc_port = free_port(socket.AF_INET6), free_port(socket.AF_INET6)
    server = serve_process("--host", host, "--http-port", str(http), "--grpc-port", str(grpc_port))
    try:
        server.wait_for("ready")
        loopbacks = ["[::1]"] + (["127.0.0.1"] if host == "::" else [])
        for address in loopbacks:
            assert httpx.get(f"http://{address}:{http}/v2/health/ready", timeout=10).status_code == 200
            with grpc.insecure_channel(f"{address}:{grpc_port}") as channel:
                health = health_pb2_grpc.HealthStub(channel).Check(
                    health_pb2.HealthCheckRequest(), timeout=10
                )
                assert health.status == health_pb2.HealthCheckResponse.SERVING
                poses = pb_grpc.PoseServiceStub(channel).Predict(
                    pb.PredictRequest(windows=[window_message(W)])
                )
                assert len(poses.poses) == 1
        env = {k: v for k, v in os.environ.items() if not k.startswith("PEPNET_")}
        env |= {"PEPNET_HOST": host, "PEPNET_HTTP_PORT": str(http)}
        check = subprocess.run([sys.executable, ROOT / "docker" / "healthcheck.py"], env=env, timeout=30)
        assert check.returncode == 0  # the health check follows the host
    finally:
        assert server.stop() == 0


def _no_ci(home: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in CI_MARKERS and k != "XDG_CACHE_HOME"}
    return {**env, "HOME": str(home)}


def test_onnxruntime_writes_no_device_id_in_the_server_or_the_local_model(tmp_path):
    home = tmp_path / "server-home"
    home.mkdir()
    server = serve_process(env=_no_ci(home))
    try:
        server.urls()
    finally:
        assert server.stop() == 0
    assert list(home.rglob("*")) == []
    home = tmp_path / "local-home"
    home.mkdir()
    code = "import sys; from pepnet_client.local import LocalPoseModel; LocalPoseModel(sys.argv[1])"
    env = {**_no_ci(home), "PYTHONPATH": str(ROOT / "clients" / "python" / "src")}
    subprocess.run([sys.executable, "-c", code, str(tiny_model())], env=env, check=True, timeout=60)
    assert list(home.rglob("*")) == []
    # the check itself: without the setting, onnxruntime does write one
    bare = tmp_path / "bare-home"
    bare.mkdir()
    code = "import sys, onnxruntime as o; o.InferenceSession(sys.argv[1], providers=['CPUExecutionProvider'])"
    env = {**_no_ci(bare), "ORT_DISABLE_TELEMETRY": "0"}
    subprocess.run([sys.executable, "-c", code, str(tiny_model())], env=env, check=True, timeout=60)
    assert (bare / ".cache" / "Microsoft" / "DeveloperTools" / ".onnxruntime" / "deviceid").is_file()


@pytest.fixture(scope="module")
def guarded():
    s = ServerThread(auth_token=TOKEN)
    yield s
    s.stop()


def test_two_authorization_values_are_refused_on_both_doors(guarded):
    url = f"{guarded.url}/v1/poses"
    good, bad = ("authorization", f"Bearer {TOKEN}"), ("authorization", "Bearer wrong")
    for headers in ([good, bad], [bad, good], [good, good]):
        r = httpx.post(url, json=window_json(W), headers=headers, timeout=30)
        assert r.status_code == 401 and r.json()["reason"] == "unauthenticated"
    for value in (f"bearer {TOKEN}", f"Bearer  {TOKEN}", f"BEARER {TOKEN}"):  # documented: accepted
        assert (
            httpx.post(url, json=window_json(W), headers=[("authorization", value)], timeout=30).status_code
            == 200
        )
    request = pb.PredictRequest(windows=[window_message(W)])
    with grpc.insecure_channel(guarded.target) as channel:
        stub = pb_grpc.PoseServiceStub(channel)
        for metadata in ([good, bad], [bad, good], [good, good]):
            with pytest.raises(grpc.RpcError) as caught:
                stub.Predict(request, metadata=metadata, timeout=30)
            assert caught.value.code() == grpc.StatusCode.UNAUTHENTICATED
        assert (
            len(stub.Predict(request, metadata=[("authorization", f"bearer  {TOKEN}")], timeout=30).poses)
            == 1
        )


def test_the_health_check_follows_the_environment_outside_a_container(tmp_path, monkeypatch):
    """On a host PID 1 is an init such as systemd, and its children are anyone's: another
    `pepnet serve` there is not the server this check was started for."""
    check = runpy.run_path(str(ROOT / "docker" / "healthcheck.py"))
    proc = tmp_path / "proc"
    serve = ["/x/bin/pepnet", "serve", "--http-port", "9001"]
    for pid, argv, children in (("1", ["/sbin/init", "splash"], "7"), ("7", serve, "")):
        (proc / pid / "task" / pid).mkdir(parents=True)
        (proc / pid / "cmdline").write_bytes("\0".join(argv).encode() + b"\0")
        (proc / pid / "task" / pid / "children").write_text(children)
    monkeypatch.setenv("PEPNET_HTTP_PORT", "9002")
    assert check["server_argv"](proc) == []
    assert check["address"]([], None) == "127.0.0.1:9002"
    assert check["address"]([], "[::1]:9003") == "[::1]:9003"
    server = ServerThread()
    try:
        env = {k: v for k, v in os.environ.items() if not k.startswith("PEPNET_")}
        given = f"127.0.0.1:{server.server.http_port}"
        script = ROOT / "docker" / "healthcheck.py"
        assert subprocess.run([sys.executable, script, given], env=env, timeout=30).returncode == 0
        env["PEPNET_HTTP_PORT"] = str(server.server.http_port)
        assert subprocess.run([sys.executable, script], env=env, timeout=30).returncode == 0
    finally:
        server.stop()
