"""Helpers for the SDK tests: `pepnet serve` processes on fixed loopback ports (so one can be restarted
where it was), and a long stream of real windows with onnxruntime's pose for each."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import numpy as np
from server_support import direct, real_windows, serve_process, tiny_model

from pepnet.launcher import ServeProcess

CLIENTS = Path(__file__).resolve().parent.parent / "clients"
sys.path.insert(0, str(CLIENTS / "python" / "src"))  # the SDK is its own distribution, not part of pepnet


_handed_out: set[int] = set()


def free_port() -> int:
    """A free port never handed out before in this process: the kernel may give a closed port again,
    and two servers (or both doors of one) on one port would answer each other's clients."""
    while True:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in _handed_out:
            _handed_out.add(port)
            return port


class Server:
    """`pepnet serve` with the test model on two fixed ports; `start` again after a stop or kill."""

    def __init__(self, **env: str):
        self.http_port, self.grpc_port = free_port(), free_port()
        self.env = {"PEPNET_MAX_BATCH": "16", "PEPNET_GRACE_PERIOD_S": "30", **env}
        self.process: ServeProcess | None = None

    @property
    def target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def start(self, wait: bool = True) -> Server:
        self.process = serve_process(
            "--model", str(tiny_model()), "--http-port", str(self.http_port),
            "--grpc-port", str(self.grpc_port), env=self.env,
        )  # fmt: skip
        if wait:
            self.process.wait_for("ready")
        return self

    def close(self) -> None:
        if self.process is not None:
            self.process.close()


def stream_windows(count: int) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """`count` windows of N + 1 real IJRR events (the fixture windows over and over; seq i is window
    i % len), and onnxruntime's [count, 10] poses for them."""
    distinct = real_windows()
    poses = direct(distinct)
    index = np.arange(count) % len(distinct)
    return [distinct[i] for i in index], poses[index]
