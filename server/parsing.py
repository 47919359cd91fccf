"""Parser processes for big JSON bodies, so that the event loop (health checks, every other client)
is not stalled while one is read.

orjson and pydantic hold the GIL for the whole of one call: in a thread, one 6 MiB body still
stopped the loop for 30-85 ms at a time. A worker process parses and validates the body and sends
back the windows as numpy arrays (small: 12 bytes an event against about 20 of JSON). Its errors
are the same ServeErrors, raised here again, so every message is the one inline parsing gives.

The workers are forked from a forkserver (the server's own threads, onnxruntime's and gRPC's, make
a plain fork unsafe), which imports the parse functions' modules once. At most `workers` bodies are
in the workers at once; the others wait here, held in the memory budget like every body read. A
worker that dies (killed, out of memory) breaks the pool: it is rebuilt, and the body it was reading
is answered 503 `not_ready` (retry).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import threading
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import TypeVar

from pepnet.server.core import ServeError

log = logging.getLogger("pepnet.server")
T = TypeVar("T")
# the modules whose parse functions the workers run: imported once, in the forkserver
PRELOAD = ["pepnet.server.rest", "pepnet.server.oip"]


def _exit_with_the_server() -> None:
    """In each worker: exit when the server does. A worker holds both ends of its job queue and the
    forkserver's lifeline, so without this a killed server (SIGKILL) would leave both behind. Ctrl-C
    reaches the whole process group: the server drains and ends the workers, which ignore it
    (otherwise each prints a KeyboardInterrupt traceback into the JSON logs)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    server = multiprocessing.parent_process()
    assert server is not None

    def watch() -> None:
        multiprocessing.connection.wait([server.sentinel])
        os._exit(0)

    threading.Thread(target=watch, name="pepnet-parse-watch", daemon=True).start()


def _context() -> multiprocessing.context.BaseContext:
    if "forkserver" not in multiprocessing.get_all_start_methods():
        return multiprocessing.get_context("spawn")  # Windows
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)
    return context


class ParsePool:
    def __init__(self, workers: int):
        self.workers = workers
        self.restarts = 0
        self._context = _context()
        self._pool = self._new()
        self._slots = asyncio.Semaphore(workers)

    def _new(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, self._context, _exit_with_the_server)

    async def start(self) -> None:
        """Start the workers now (the forkserver imports the server's modules: about a second),
        not on the first big body."""
        loop = asyncio.get_running_loop()
        await asyncio.gather(*(loop.run_in_executor(self._pool, os.getpid) for _ in range(self.workers)))

    async def run(self, job: Callable[[], T]) -> T:
        """job() in a worker; `job` and its result are pickled (a functools.partial of a module's
        function and its arguments)."""
        async with self._slots:
            pool = self._pool
            try:
                future = pool.submit(job)
            except BrokenProcessPool:  # a worker died while idle: not this body's doing
                pool = self._rebuild(pool)
                future = pool.submit(job)
            try:
                return await asyncio.wrap_future(future)
            except BrokenProcessPool:
                self._rebuild(pool)
                raise ServeError(
                    "not_ready", "server: the parser process stopped while reading this body; retry"
                ) from None

    def pids(self) -> list[int]:
        """The workers' process ids (the executor has no public accessor)."""
        return list(self._pool._processes or {})

    def _rebuild(self, broken: ProcessPoolExecutor) -> ProcessPoolExecutor:
        if self._pool is broken:  # not rebuilt yet by another body that saw the same crash
            self.restarts += 1
            log.warning("parser process stopped; starting another", extra={"restarts": self.restarts})
            broken.shutdown(wait=False, cancel_futures=True)
            self._pool = self._new()
        return self._pool

    def close(self) -> None:
        """After the doors have closed (the workers are idle): end them and wait, so that their
        queues' semaphores are released (else multiprocessing's resource tracker reports them
        leaked, in plain text, at exit)."""
        self._pool.shutdown(wait=True, cancel_futures=True)
