"""Container health check: exit 0 when the pose server in this container is ready, 1 otherwise.

Standard library only (slim images have no curl) and no pepnet import, so it costs little every
few seconds. It follows the server's settings as the server got them: the REST port from the
`--http-port` flag of the container's `pepnet serve` process (flags after the image name go there),
else `PEPNET_HTTP_PORT`, else the default; https when `PEPNET_TLS_CERT` is set (loopback, so the
certificate is not verified), and the bearer token when one is set (needed only with
`PEPNET_AUTH_OPEN_HEALTH=false`).
"""

from __future__ import annotations

import os
import ssl
import sys
import urllib.error
import urllib.request
from pathlib import Path

READY_PATH = "/v2/health/ready"  # 200 when the model can answer; 503 while loading or draining
DEFAULT_HTTP_PORT = "8000"  # ServerSettings.http_port (tests/test_deploy.py checks they agree)


def flag(argv: list[str], name: str) -> str | None:
    """The value of `--name V` or `--name=V` in a command line (the last one wins, as in the CLI)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def server_argv(proc: Path = Path("/proc")) -> list[str]:
    """The command line of the container's `pepnet serve`: PID 1 (the entry point), or a child of
    PID 1 (under an init such as `docker run --init`); [] when neither runs it."""
    try:
        children = (proc / "1" / "task" / "1" / "children").read_text().split()
    except OSError:
        children = []
    for pid in ["1", *children]:
        try:
            argv = (proc / pid / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except OSError:
            continue
        if "serve" in argv and any(Path(a).name == "pepnet" for a in argv[:3]):
            return argv
    return []


def http_port(argv: list[str]) -> str:
    return flag(argv, "--http-port") or os.environ.get("PEPNET_HTTP_PORT") or DEFAULT_HTTP_PORT


def main() -> int:
    tls = bool(os.environ.get("PEPNET_TLS_CERT"))
    port = http_port(server_argv())
    url = f"{'https' if tls else 'http'}://127.0.0.1:{port}{READY_PATH}"
    token = os.environ.get("PEPNET_AUTH_TOKEN")
    request = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    context = ssl._create_unverified_context() if tls else None
    try:
        with urllib.request.urlopen(request, timeout=2.5, context=context) as response:
            return 0 if response.status == 200 else 1
    except (urllib.error.URLError, OSError) as err:  # HTTPError (the 503) is a URLError
        print(f"not ready: {url}: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
