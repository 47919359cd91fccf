"""Container health check: exit 0 when the pose server in this container is ready, 1 otherwise.

Standard library only (slim images have no curl) and no pepnet import, so it costs little every
few seconds. It follows the server's settings as the server got them: the REST port and host from
the `--http-port` and `--host` flags of the container's `pepnet serve` (flags after the image name
go there), else `PEPNET_HTTP_PORT` and `PEPNET_HOST`, else the defaults; https when
`PEPNET_TLS_CERT` is set (loopback, so the certificate is not verified), and the bearer token when
one is set (needed only with `PEPNET_AUTH_OPEN_HEALTH=false`).

The container's `pepnet serve` is PID 1 (the entry point) or a child of a container init as PID 1
(`docker run --init`). Anywhere else (a host, under systemd or nohup) PID 1's children are other
people's processes: the check follows the environment only, or the address it is given:
`python healthcheck.py [HOST:]PORT`.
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
DEFAULT_HOST = "127.0.0.1"  # ServerSettings.host
CONTAINER_INITS = {"docker-init", "tini", "dumb-init", "catatonit"}  # what `--init` runs as PID 1


def flag(argv: list[str], name: str) -> str | None:
    """The value of `--name V` or `--name=V` in a command line (the last one wins, as in the CLI)."""
    value = None
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def _cmdline(proc: Path, pid: str) -> list[str]:
    try:
        return (proc / pid / "cmdline").read_bytes().decode(errors="replace").split("\0")
    except OSError:
        return []


def _is_serve(argv: list[str]) -> bool:
    return "serve" in argv and any(Path(a).name == "pepnet" for a in argv[:3])


def server_argv(proc: Path = Path("/proc")) -> list[str]:
    """The command line of the container's `pepnet serve`: PID 1, or a child of a container init
    that is PID 1; [] when neither runs it (outside a container, the environment says)."""
    first = _cmdline(proc, "1")
    if _is_serve(first):
        return first
    if not first or Path(first[0]).name not in CONTAINER_INITS:
        return []
    try:
        children = (proc / "1" / "task" / "1" / "children").read_text().split()
    except OSError:
        children = []
    return next((argv for argv in (_cmdline(proc, pid) for pid in children) if _is_serve(argv)), [])


def http_port(argv: list[str]) -> str:
    return flag(argv, "--http-port") or os.environ.get("PEPNET_HTTP_PORT") or DEFAULT_HTTP_PORT


def loopback(host: str) -> str:
    """Where to reach a server that listens on `host` from inside its machine, as a URL's host."""
    if host in ("", "0.0.0.0", "::"):  # every address ("::" is dual-stack): loopback answers
        return "127.0.0.1"
    return f"[{host}]" if ":" in host else host


def address(argv: list[str], given: str | None) -> str:
    """host:port of the server: the one given, else the server's flags and environment."""
    if given:
        host, _, port = given.rpartition(":")
        return f"{loopback(host.strip('[]') or DEFAULT_HOST)}:{port}"
    host = flag(argv, "--host") or os.environ.get("PEPNET_HOST") or DEFAULT_HOST
    return f"{loopback(host)}:{http_port(argv)}"


def main(args: list[str]) -> int:
    tls = bool(os.environ.get("PEPNET_TLS_CERT"))
    url = f"{'https' if tls else 'http'}://{address(server_argv(), args[0] if args else None)}{READY_PATH}"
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
    sys.exit(main(sys.argv[1:]))
