"""Run the built server image as a container would, without a container engine, and check it from
outside. docker/test-image.sh builds the image, mounts its root file system (`buildah mount`) and
calls this with the project's venv (it needs pepnet's stubs, onnxruntime and tritonclient):

    python docker/probe_image.py --rootfs MOUNT --config CONFIG.json [--max-mb 250]

CONFIG.json is what `buildah inspect --type image` prints (the Docker config in it is used).
The container: a private mount and PID namespace (`unshare --mount --pid`), the root file system
bind-mounted read-only, /proc, a tmpfs /tmp and a minimal /dev (with a tmpfs /dev/shm), then
`chroot --userspec` as the image's USER into its WORKDIR with only the image's ENV, running its
ENTRYPOINT plus flags: the ports (as flags, so the health check must follow them) and
`--host 127.0.0.1` (loopback only).

Checks: the HEALTHCHECK kept in the image (buildah's --format docker) and passing; readiness; one
real IJRR window over REST, pepnet gRPC and KServe v2 gRPC (tritonclient) equal to onnxruntime
called directly on the same model file; no torch, pip or onnx inside; the root file system read-only
and the server running as the image's user; the image size, per installed package, within the limit;
SIGTERM while a stream is open: every window read is answered, the stream ends UNAVAILABLE, exit 0;
every line the container wrote is a JSON object. Exit 0, or 1 naming the failed check.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import grpc
import numpy as np
import onnxruntime as ort

from pepnet.events import relative_points
from pepnet.model.data.ijrr import read_events
from pepnet.server.proto_gen import pose_service_pb2 as pb
from pepnet.server.proto_gen import pose_service_pb2_grpc as pb_grpc
from pepnet.server.wire import encode_window

ROOT = Path(__file__).resolve().parent.parent
FIXTURE = ROOT / "tests/fixtures/ijrr/shapes_rotation/events.txt"
BUNDLED = ROOT / "pepnet/assets/pepnet-tiny.onnx"
OUTPUTS = ["translation", "quaternion", "euler"]

# Entering the container: $1 the root, $2 user:group, $3 the working directory, then env -i's
# arguments (NAME=value ... command ...).
ENTER = r"""
set -eu
R=$1 U=$2 W=$3
shift 3
mount --make-rprivate /
mount --bind "$R" "$R"
mount -t proc proc "$R/proc"
mount -t tmpfs -o size=64m,mode=1777,nosuid,nodev tmpfs "$R/tmp"
mount -t tmpfs -o size=1m,mode=755,nosuid tmpfs "$R/dev"
for d in null zero full random urandom; do
  touch "$R/dev/$d"
  mount --bind "/dev/$d" "$R/dev/$d"
done
mkdir "$R/dev/shm"  # as Docker and Kubernetes give a container: the parser pool's semaphores live there
mount -t tmpfs -o size=64m,mode=1777,nosuid,nodev tmpfs "$R/dev/shm"
mount -o remount,bind,ro "$R"
exec chroot --userspec="$U" "$R" /usr/bin/env -i -C "$W" "$@"
"""

# Inside the image: bytes on disk per installed distribution (its RECORD's files that are left).
SIZES = r"""
import importlib.metadata as md, json, os
out = {}
for d in md.distributions():
    total = 0
    for f in d.files or []:
        p = d.locate_file(f)
        if os.path.isfile(p) and not os.path.islink(p):
            total += os.path.getsize(p)
    out[d.metadata["Name"]] = total
print(json.dumps(out))
"""


class Failed(Exception):
    pass


def check(ok: object, what: str) -> None:
    if not ok:
        raise Failed(what)
    print(f"probe: ok: {what}", flush=True)


def free_ports(n: int) -> list[int]:
    """n distinct free ports: all held open at once, or the kernel may hand out one port twice."""
    sockets = [socket.socket() for _ in range(n)]
    try:
        for s in sockets:
            s.bind(("127.0.0.1", 0))
        return [int(s.getsockname()[1]) for s in sockets]
    finally:
        for s in sockets:
            s.close()


def tree_bytes(root: Path) -> int:
    """Bytes of the files under root (hard links once), as `du --apparent-size` counts them."""
    seen: set[tuple[int, int]] = set()
    total = 0
    for folder, _, files in os.walk(root):
        for name in files:
            st = os.lstat(os.path.join(folder, name))
            if (st.st_dev, st.st_ino) not in seen:
                seen.add((st.st_dev, st.st_ino))
                total += st.st_size
    return total


def http(url: str, body: bytes | None = None, headers: dict[str, str] | None = None) -> tuple[int, bytes]:
    request = urllib.request.Request(url, data=body, headers=headers or {})
    try:
        with urllib.request.urlopen(request, timeout=30) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as err:
        return err.code, err.read()
    except (urllib.error.URLError, OSError):
        return 0, b""


class Container:
    """The image's ENTRYPOINT in its own mount and PID namespaces, on its read-only root."""

    def __init__(self, rootfs: Path, config: dict[str, Any], args: list[str], env: dict[str, str]):
        self.rootfs, self.config = rootfs, config
        self.user = config.get("User") or "0:0"
        self.workdir = config.get("WorkingDir") or "/"
        self.env = [*(config.get("Env") or []), *(f"{k}={v}" for k, v in env.items())]
        command = [*(config.get("Entrypoint") or []), *args]
        self.proc = subprocess.Popen(
            ["unshare", "--mount", "--pid", "--fork", "--", "sh", "-c", ENTER, "enter", str(rootfs),
             self.user, self.workdir, *self.env, *command],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        self.lines: list[tuple[str, str]] = []  # (stream, line), what `docker logs` would show
        self.readers = [
            threading.Thread(target=self._read, args=(name, pipe), daemon=True)
            for name, pipe in (("stdout", self.proc.stdout), ("stderr", self.proc.stderr))
        ]
        for t in self.readers:
            t.start()

    def _read(self, name: str, pipe: Any) -> None:
        for line in pipe:
            self.lines.append((name, line.rstrip("\n")))

    def pid(self) -> int:
        """The host PID of the entry point (PID 1 inside): unshare's one child."""
        for _ in range(200):
            path = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children")
            children = path.read_text().split() if path.exists() else []
            if children:
                return int(children[0])
            time.sleep(0.05)
        raise Failed("the container's entry point did not start")

    def exec(self, *command: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
        """A command in the running container (`docker exec`): its namespaces, root, user and ENV."""
        extra = [f"{k}={v}" for k, v in (env or {}).items()]
        enter = ["nsenter", f"--target={self.pid()}", "--mount", "--pid", "--"]
        inside = ["chroot", f"--userspec={self.user}", str(self.rootfs)]
        inside += ["/usr/bin/env", "-i", "-C", self.workdir, *self.env, *extra, *command]
        return subprocess.run(enter + inside, capture_output=True, text=True, timeout=60)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def real_window(count: int = 1025) -> dict[str, np.ndarray]:
    ev = read_events(FIXTURE, use_cache=False)
    return {"t": ev.t[:count], "x": ev.x[:count], "y": ev.y[:count], "p": ev.p[:count]}


def direct(model: Path, w: dict[str, np.ndarray], n: int) -> np.ndarray:
    """onnxruntime in this process, on the same model file and the same window: [10]."""
    session = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    events = relative_points(w["t"], w["x"], w["y"], n)[None]
    return np.concatenate(session.run(OUTPUTS, {"events": events}), axis=1)[0]


def pose_vector(pose: Any) -> np.ndarray:
    if isinstance(pose, dict):
        return np.array([*pose["translation"], *pose["quaternion"], *pose["euler"]])
    t, q, e = pose.translation, pose.quaternion, pose.euler
    return np.array([t.x, t.y, t.z, q.x, q.y, q.z, q.w, e.x, e.y, e.z])


def same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.allclose(a, b, rtol=0, atol=1e-5))


def check_kserve(target: str, w: dict[str, np.ndarray], n: int, expected: np.ndarray) -> None:
    import tritonclient.grpc as tg

    client = tg.InferenceServerClient(target)
    check(client.is_server_live() and client.is_server_ready(), "KServe v2 gRPC: ServerLive, ServerReady")
    check(client.is_model_ready("pepnet"), "KServe v2 gRPC: ModelReady")
    meta = client.get_model_metadata("pepnet", as_json=True)
    shape = meta["inputs"][0]["shape"]
    check(shape == ["-1", str(n), "3"], f"KServe v2 gRPC: ModelMetadata, events {shape}")
    tensor = tg.InferInput("events", [1, n, 3], "FP32")
    tensor.set_data_from_numpy(relative_points(w["t"], w["x"], w["y"], n)[None])
    result = client.infer("pepnet", [tensor], outputs=[tg.InferRequestedOutput(k) for k in OUTPUTS])
    got = np.concatenate([result.as_numpy(k) for k in OUTPUTS], axis=1)[0]
    check(same(got, expected), "KServe v2 gRPC: ModelInfer (tritonclient) equals onnxruntime called directly")
    client.close()


def drain_with_open_stream(box: Container, target: str, w: dict[str, np.ndarray]) -> None:
    """SIGTERM while a StreamPoses call is open: the windows sent are answered, the stream ends
    UNAVAILABLE (drained), the process exits 0."""
    sent, hold = 3, threading.Event()

    def requests() -> Any:
        for seq in range(sent):
            yield pb.StreamPosesRequest(window=encode_window(w["t"], w["x"], w["y"], w["p"], seq=seq))
        hold.wait(60)  # the client keeps its side open

    channel = grpc.insecure_channel(target)
    call = pb_grpc.PoseServiceStub(channel).StreamPoses(requests())
    answers: queue.Queue[Any] = queue.Queue()

    def read() -> None:
        try:
            for response in call:
                answers.put(response)
        except grpc.RpcError as err:
            answers.put(err)
        answers.put(None)

    threading.Thread(target=read, daemon=True).start()
    poses = [answers.get(timeout=60) for _ in range(sent)]
    ok = all(isinstance(p, pb.StreamPosesResponse) and p.HasField("pose") for p in poses)
    check(ok, f"a stream is open and answered {sent} windows")
    os.kill(box.pid(), signal.SIGTERM)
    end = answers.get(timeout=60)
    hold.set()
    code = end.code() if isinstance(end, grpc.RpcError) else None
    check(code == grpc.StatusCode.UNAVAILABLE, f"SIGTERM: the open stream ended UNAVAILABLE ({code})")
    status = box.proc.wait(60)
    check(status == 0, f"SIGTERM: drained and exited with status 0 (got {status})")
    channel.close()


def probe(rootfs: Path, config: dict[str, Any], max_mb: float) -> None:
    started = time.perf_counter()
    health = (config.get("Healthcheck") or {}).get("Test")
    check(health and health[0] == "CMD", f"the image keeps its HEALTHCHECK ({health})")
    check(config.get("StopSignal") == "SIGTERM", "STOPSIGNAL SIGTERM")
    uid, gid = (int(x) for x in (config.get("User") or "0:0").split(":"))
    check(uid != 0 and gid != 0, f"USER {uid}:{gid} is not root")

    http_port, grpc_port = free_ports(2)
    args = ["--http-port", str(http_port), "--grpc-port", str(grpc_port), "--host", "127.0.0.1"]
    box = Container(rootfs, config, args, {"PEPNET_INTRA_OP_THREADS": "1", "PEPNET_GRACE_PERIOD_S": "10"})
    base, target = f"http://127.0.0.1:{http_port}", f"127.0.0.1:{grpc_port}"
    try:
        deadline = time.monotonic() + 180
        while http(base + "/v2/health/ready")[0] != 200:
            if box.proc.poll() is not None or time.monotonic() > deadline:
                raise Failed(f"not ready (exit {box.proc.poll()}): {box.lines[-20:]}")
            time.sleep(0.2)
        check(True, f"ready after {time.perf_counter() - started:.1f} s")

        ran = box.exec(*health[1:])
        check(ran.returncode == 0, f"HEALTHCHECK {health[1:]} passes, port set by flag ({ran.stderr})")
        ran = box.exec(*health[1:], env={"PEPNET_HTTP_PORT": "1"})
        check(ran.returncode == 0, "HEALTHCHECK: the --http-port flag wins over PEPNET_HTTP_PORT")

        status = Path(f"/proc/{box.pid()}/status").read_text()
        ids = {line.split(":")[0]: line.split()[1:] for line in status.splitlines() if ":" in line}
        check(ids["Uid"][0] == str(uid) and ids["Gid"][0] == str(gid), f"the server runs as {uid}:{gid}")
        ran = box.exec("python", "-c", "import torch")
        check(ran.returncode != 0 and "No module named 'torch'" in ran.stderr, "no torch in the image")
        for module in ("pip", "onnx", "setuptools"):
            ran = box.exec("python", "-c", f"import {module}")
            check(ran.returncode != 0 and "No module named" in ran.stderr, f"no {module} in the image")
        ran = box.exec("python", "-c", "open('/opt/pepnet/written', 'w')")
        read_only = ran.returncode != 0 and "Read-only file system" in ran.stderr
        check(read_only, "the root file system is read-only")
        ran = box.exec("python", "-c", "open('/tmp/written', 'w').write('x')")
        check(ran.returncode == 0, "/tmp is writable")

        ran = box.exec("python", "-c", SIZES)
        sizes = json.loads(ran.stdout)
        total = tree_bytes(rootfs)
        print("probe: image size, per installed package (MB):")
        for name, n in sorted(sizes.items(), key=lambda kv: -kv[1]):
            if n >= 0.5e6:
                print(f"probe:   {name:28s} {n / 1e6:6.1f}")
        venv = sum(sizes.values())
        print(f"probe:   {'all packages':28s} {venv / 1e6:6.1f}")
        print(f"probe:   {'base, user, health check':28s} {(total - venv) / 1e6:6.1f}")
        check(total <= max_mb * 1e6, f"image size {total / 1e6:.1f} MB <= {max_mb:g} MB")

        code, body = http(base + "/v1/model")
        info = json.loads(body)
        model = BUNDLED
        check(
            code == 200 and info["sha256"] == hashlib.sha256(model.read_bytes()).hexdigest(),
            f"the image serves the bundled model ({info.get('variant')}, N = {info.get('num_points')})",
        )
        n = int(info["num_points"])
        w = real_window(n + 1)
        expected = direct(model, w, n)

        body = json.dumps({k: v.tolist() for k, v in w.items()}).encode()
        code, answer = http(base + "/v1/poses", body, {"Content-Type": "application/json"})
        check(code == 200, f"REST /v1/poses answers ({code} {answer[:200]!r})")
        got = pose_vector(json.loads(answer)["poses"][0])
        check(same(got, expected), "REST: the pose equals onnxruntime called directly")

        with grpc.insecure_channel(target) as channel:
            stub = pb_grpc.PoseServiceStub(channel)
            window = encode_window(w["t"], w["x"], w["y"], w["p"])
            reply = stub.Predict(pb.PredictRequest(windows=[window]), timeout=30)
            check(same(pose_vector(reply.poses[0]), expected), "gRPC Predict: equals onnxruntime directly")
        if (ROOT / "server/kserve.py").is_file():  # the KServe v2 gRPC door
            check_kserve(target, w, n, expected)

        drain_with_open_stream(box, target, w)
    finally:
        box.stop()
        for t in box.readers:
            t.join(10)
    bad = []
    for stream, line in box.lines:
        try:
            if not isinstance(json.loads(line), dict):
                bad.append((stream, line))
        except ValueError:
            bad.append((stream, line))
    check(box.lines and not bad, f"all {len(box.lines)} log lines are JSON objects {bad[:3]}")
    messages = [json.loads(line).get("msg") for _, line in box.lines]
    check({"ready", "draining", "stopped"} <= set(messages), "the logs tell ready, draining, stopped")
    print(f"probe: all checks passed in {time.perf_counter() - started:.1f} s", flush=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rootfs", type=Path, required=True, help="the image's mounted root file system")
    parser.add_argument("--config", type=Path, required=True, help="the image's Docker config (JSON)")
    parser.add_argument("--max-mb", type=float, default=250.0, help="largest image allowed (MB)")
    args = parser.parse_args()
    try:
        config = json.loads(args.config.read_text())
        config = config.get("Docker", {}).get("config", config)  # all of `buildah inspect`, or the config
        probe(args.rootfs, config, args.max_mb)
    except (Failed, AssertionError, subprocess.TimeoutExpired, queue.Empty) as err:
        print(f"probe: FAILED: {err}", file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
