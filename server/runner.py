"""One process, two front doors, one batcher: start REST and gRPC around one engine, load the
model while health says NOT_SERVING, and on SIGTERM drain without dropping accepted work.

Shutdown, in order: readiness false (REST 503, gRPC health NOT_SERVING); after
`shutdown_delay_s` the doors stop taking new requests and streams stop reading;
in-flight requests and the windows that streams have read are answered within
`grace_period_s` (windows still computing then are answered `not_ready`, and
streams have WRITE_MARGIN_S more to write them and their status); the batcher
answers what is queued; exit 0.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import resource
import signal
import socket
from collections.abc import Iterator

import grpc
import uvicorn

from pepnet.server import logs
from pepnet.server.connections import limited_protocol
from pepnet.server.core import PortError, ServeError
from pepnet.server.engine import Engine, State
from pepnet.server.grpc_door import WRITE_MARGIN_S, create_grpc_server
from pepnet.server.model import ModelError
from pepnet.server.rest import Gate, create_app
from pepnet.server.settings import ServerSettings

log = logging.getLogger("pepnet.server")
EXIT_CONFIG = 2  # the model file or a setting is unusable
EXIT_PORT = 3  # a door cannot listen (the port is taken)
SPARE_FILES = 128  # file descriptors kept for what is not a connection: the model, listeners, workers, logs


def raise_file_limit() -> int:
    """Raise the soft limit on open files to the hard one (as nginx's worker_rlimit_nofile and Go's
    runtime do: the soft default, often 1024, would cap connections far below what the host
    allows); the limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != hard:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
            soft = hard
        except (ValueError, OSError):  # an infinite hard limit is above the kernel's nr_open
            pass
    return soft


def fit_to_file_limit(settings: ServerSettings, limit: int) -> ServerSettings:
    """The settings with both doors' connection caps lowered, in proportion, where together (with the
    probe connections and SPARE_FILES) they would not fit in `limit` open files: a server that runs
    out of descriptors cannot even accept a health check."""
    s = settings
    room = limit - SPARE_FILES - s.http_probe_connections
    wanted = s.http_max_connections + s.grpc_max_connections
    if wanted <= room:
        return s
    scale = max(room, 2) / wanted
    caps = {
        "http_max_connections": max(1, int(s.http_max_connections * scale)),
        "grpc_max_connections": max(1, int(s.grpc_max_connections * scale)),
    }
    log.warning(
        "connection caps lowered to fit the file limit",
        extra={"file_limit": limit, **caps, "asked": wanted},
    )
    return s.model_copy(update=caps)


class _Uvicorn(uvicorn.Server):
    @contextlib.contextmanager
    def capture_signals(self) -> Iterator[None]:  # the runner owns the signals of the process
        yield


class PoseServer:
    """The engine and both doors. `start` listens, `load` makes it ready, `drain` ends it."""

    def __init__(self, settings: ServerSettings):
        self.file_limit = raise_file_limit()
        settings = self.settings = fit_to_file_limit(settings, self.file_limit)
        self.engine = Engine(settings)  # reads the model's metadata: a bad file fails here, no port opened
        self.http_port = self.grpc_port = 0
        self._grpc: grpc.aio.Server | None = None
        self._http: _Uvicorn | None = None
        self._http_task: asyncio.Task[None] | None = None
        self._app: Gate | None = None

    async def start(self) -> None:
        s = self.settings
        check_free(s.host, s.http_port)
        self._grpc, self.grpc_port = await create_grpc_server(self.engine)
        await self._grpc.start()
        self._app = create_app(self.engine)
        config = uvicorn.Config(
            self._app,
            host="" if s.host == "::" else s.host,  # "": every address, IPv4 and IPv6, as gRPC's [::]
            port=s.http_port,
            http=limited_protocol(
                self.engine.metrics,
                s.http_max_connections,
                s.http_max_connections_per_client,
                s.http_probe_connections,
                s.header_timeout_s,
            ),
            lifespan="off",
            log_config=None,
            access_log=False,
            server_header=False,
            timeout_keep_alive=s.http_keepalive_timeout_s,  # type: ignore[arg-type]  # float works
            timeout_graceful_shutdown=s.grace_period_s,  # type: ignore[arg-type]  # so does this one
            ssl_certfile=s.tls_cert,
            ssl_keyfile=s.tls_key,
        )
        self._http = _Uvicorn(config)
        # uvicorn binds itself: asyncio then sets TCP_NODELAY on every connection (on a socket made
        # here it would not, and Nagle + delayed ACKs add 40 ms to each keep-alive request)
        self._http_task = asyncio.create_task(self._http.serve())
        while not self._http.started:
            if self._http_task.done():  # uvicorn logs why and exits when it cannot bind
                raise PortError(f"http: cannot listen on {s.host}:{s.http_port}")
            await asyncio.sleep(0.01)
        self.http_port = self._http.servers[0].sockets[0].getsockname()[1]
        log.info(
            "listening",
            extra={
                "host": s.host,
                "http_port": self.http_port,
                "grpc_port": self.grpc_port,
                "tls": s.tls,
                "http_max_connections": s.http_max_connections,
                "grpc_max_connections": s.grpc_max_connections,
                "file_limit": self.file_limit,
            },
        )

    async def load(self) -> None:
        await self.engine.load()
        log.info("ready", extra={"model": str(self.settings.model), "sha256": self.engine.sha256})

    async def drain(self) -> None:
        engine, s = self.engine, self.settings
        if engine.state is not State.STOPPED:
            await engine.set_state(State.DRAINING)
        log.info(
            "draining", extra={"shutdown_delay_s": s.shutdown_delay_s, "grace_period_s": s.grace_period_s}
        )
        await asyncio.sleep(s.shutdown_delay_s)
        engine.stopping.set()
        if self._app is not None:
            self._app.bodies.stop()
        if self._http is not None:
            self._http.should_exit = True
        waits = [t for t in (self._http_task,) if t is not None]
        if self._grpc is not None:
            waits.append(asyncio.ensure_future(self._grpc.stop(s.grace_period_s + WRITE_MARGIN_S)))
        await asyncio.gather(*waits)
        await engine.close()
        log.info("stopped")

    async def run(self, stop: asyncio.Event) -> None:
        await self.start()
        try:
            loading = asyncio.ensure_future(self.load())
            stopped = asyncio.ensure_future(stop.wait())
            await asyncio.wait([loading, stopped], return_when=asyncio.FIRST_COMPLETED)
            if loading.done():
                loading.result()  # a model that fails to load ends the process
                await stopped
            else:
                loading.cancel()
        finally:
            await self.drain()


def serve(settings: ServerSettings) -> int:
    """Run until SIGTERM or SIGINT; the exit status (2: the model or a setting is unusable)."""
    logs.configure(settings.log_level)

    async def main() -> None:
        server = PoseServer(settings)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()

        def on_signal(sig: signal.Signals) -> None:
            if stop.is_set():  # a second signal: the operator does not want to wait
                log.warning("second signal, exiting without draining", extra={"signal": sig.name})
                os._exit(1)
            log.info("signal", extra={"signal": sig.name})
            stop.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, on_signal, sig)
        await server.run(stop)

    try:
        asyncio.run(main())
    except PortError as err:
        log.error("cannot serve", extra={"error": str(err)})
        return EXIT_PORT
    except (ModelError, ServeError, OSError) as err:
        log.error("cannot serve", extra={"error": str(err)})
        return EXIT_CONFIG
    return 0


def check_free(host: str, port: int) -> None:
    """Fail with one clear message when the REST port is taken (uvicorn would log a traceback)."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as err:
        raise PortError(f"http: cannot listen on {host}:{port} ({err.strerror})") from None
    family, kind, proto, _, address = infos[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind(address)
        except OSError as err:
            raise PortError(f"http: cannot listen on {host}:{port} ({err.strerror})") from None
