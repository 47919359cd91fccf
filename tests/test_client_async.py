"""AsyncPoseClient (grpc.aio, httpx.AsyncClient) against a real server: the sync client's poses on
every transport, the server's errors, and the resumable stream fed from an async generator."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from client_support import CLIENTS  # noqa: F401  (puts the SDK on sys.path)
from pepnet_client import Pose, PoseClient, PoseError, Window
from pepnet_client.aio import AsyncPoseClient
from server_support import ServerThread, metric, real_windows


@pytest.fixture(scope="module")
def server():
    s = ServerThread(max_windows=8)
    yield s
    s.stop()


def windows() -> list[Window]:
    return [Window.of(w["t"], w["x"], w["y"], w["p"], seq=i) for i, w in enumerate(real_windows()[:6])]


def rows(poses: list[Pose]) -> np.ndarray:
    return np.array([[*p.translation, *p.quaternion, *p.euler] for p in poses])


def test_async_predict_and_model_info_match_the_sync_client(server):
    ws = windows()
    with PoseClient(server.url, grpc_target=server.target) as sync:
        expected = rows(sync.predict(ws))
        info = sync.model_info()

    async def main():
        async with AsyncPoseClient(server.url, grpc_target=server.target) as client:
            for via in ("grpc", "protobuf", "json"):
                poses = await client.predict(ws, via=via)
                assert [p.seq for p in poses] == [w.seq for w in ws]
                np.testing.assert_allclose(rows(poses), expected, atol=1e-6)
            assert await client.model_info() == info
            bad = Window.of(ws[0].t, ws[0].x, np.full(len(ws[0]), 180))
            for via in ("grpc", "json"):
                with pytest.raises(PoseError) as caught:
                    await client.predict([ws[0], bad], via=via)
                assert caught.value.field == "windows[1].y" and caught.value.reason == "invalid_argument"

    asyncio.run(main())


def test_async_stream_is_the_resumable_session(server):
    ws = windows()

    class Unplugged(RuntimeError):
        pass

    async def camera(fail: bool):
        for w in ws:
            await asyncio.sleep(0)
            yield w
        if fail:
            raise Unplugged("camera went away")

    async def main():
        async with AsyncPoseClient(grpc_target=server.target) as client:
            stream = client.stream(camera(False), max_in_flight=2)
            seqs = [a.seq async for a in stream]
            assert seqs == [w.seq for w in ws] and stream.stats.max_buffered <= 2
            got = []
            with pytest.raises(Unplugged, match="camera went away"):
                async for a in client.stream(camera(True)):
                    got.append(a.seq)
            assert got == [w.seq for w in ws]
            async for _ in client.stream(camera(False)):
                break  # leaving early cancels the call
            for _ in range(100):
                if not metric(server.engine.metrics.render().decode(), "pepnet_open_streams"):
                    break
                await asyncio.sleep(0.05)
            assert metric(server.engine.metrics.render().decode(), "pepnet_open_streams") == 0

    asyncio.run(main())
