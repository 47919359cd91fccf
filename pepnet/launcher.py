"""`pepnet serve` as a subprocess (the demo, the benchmarks and the tests start servers this way):
free ports unless the arguments name some, its JSON log lines collected as they come."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping
from typing import Any


class ServeProcess:
    """`pepnet serve *args` with `env` over this process's environment; the ports come from its
    "listening" log line (`wait_for("listening")`, or `urls()` once it is ready)."""

    def __init__(self, *args: str, env: Mapping[str, str] | None = None):
        cmd = [sys.executable, "-m", "pepnet", "serve", "--http-port", "0", "--grpc-port", "0", *args]
        self.proc = subprocess.Popen(
            cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, **(env or {})}
        )
        self.lines: list[dict[str, Any]] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            try:
                self.lines.append(json.loads(line))
            except json.JSONDecodeError:
                self.lines.append({"msg": line.rstrip()})

    def wait_for(self, msg: str, timeout: float = 120) -> dict[str, Any]:
        """The first log line `msg`, waiting for it; RuntimeError when the server exits first."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if line.get("msg") == msg:
                    return line
            if self.proc.poll() is not None and not self._reader.is_alive():
                break
            time.sleep(0.05)
        tail = "\n".join(json.dumps(line) for line in self.lines[-20:])
        raise RuntimeError(
            f"server: no {msg!r} log line from `pepnet serve` (exit {self.proc.poll()}):\n{tail}"
        )

    def urls(self) -> tuple[str, str]:
        """Once ready: the REST URL and the gRPC target on loopback."""
        ports = self.wait_for("listening")
        self.wait_for("ready")
        return f"http://127.0.0.1:{ports['http_port']}", f"127.0.0.1:{ports['grpc_port']}"

    def logs(self, msg: str) -> Iterator[dict[str, Any]]:
        return (line for line in list(self.lines) if line.get("msg") == msg)

    def stop(self, timeout: float = 30) -> int:
        """SIGTERM (the server drains and exits), killed after `timeout`; the exit status."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                return self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        return self.close()

    def close(self) -> int:
        """Killed at once, if still running; the exit status."""
        if self.proc.poll() is None:
            self.proc.kill()
        return self.proc.wait(10)
