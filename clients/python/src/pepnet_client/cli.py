"""`pepnet-client stream FILE --server HOST:PORT [--server ...] --out poses.txt`: an event file through
a resumable gRPC stream, the poses written as TUM / IJRR groundtruth lines (docs/CLIENTS.md)."""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from pepnet_client.client import PoseClient
from pepnet_client.files import read_events, write_tum
from pepnet_client.filter import PoseFilter
from pepnet_client.pose import Pose, PoseError
from pepnet_client.windower import Window, Windower


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="pepnet-client", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    s = sub.add_parser("stream", help="stream an events.txt file to a pepnet server, write the poses")
    s.add_argument("file", type=Path, help="IJRR / RPG events.txt: t (seconds) x y p per line")
    s.add_argument(
        "--server", action="append", required=True, help="gRPC target HOST:PORT (repeat: fallbacks)"
    )
    s.add_argument("--out", type=Path, default=Path("poses.txt"), help="TUM lines (default poses.txt)")
    s.add_argument("--token", default=None, help="the server's bearer token")
    s.add_argument("--max-in-flight", type=int, default=32)
    s.add_argument("--window-timeout", type=float, default=30.0, help="seconds before a window is given up")
    s.add_argument(
        "--smooth", action="store_true", help="smooth the poses with the SDK's PoseFilter (one-euro)"
    )
    s.add_argument("--quiet", action="store_true", help="no progress line")
    args = parser.parse_args(argv)
    return stream(args)


def stream(args: argparse.Namespace) -> int:
    if not args.file.is_file():
        print(f"pepnet-client: file: no such file {args.file}", file=sys.stderr)
        return 2
    first, *fallbacks = args.server
    errors = 0
    try:
        with PoseClient(grpc_target=first, token=args.token, timeout_s=args.window_timeout) as client:
            client.wait_until_ready(timeout_s=args.window_timeout)
            n = client.model_info().num_points
            session = client.stream(
                windows(args.file, n),
                fallback_targets=fallbacks,
                max_in_flight=args.max_in_flight,
                filter=PoseFilter() if args.smooth else None,
            )
            start = time.monotonic()

            def poses() -> Iterator[Pose]:
                nonlocal errors
                for i, answer in enumerate(session, start=1):
                    if isinstance(answer, PoseError):
                        errors += 1
                        print(f"\nwindow {answer.seq}: {answer.reason}: {answer.message}", file=sys.stderr)
                        continue
                    if not args.quiet and (i % 20 == 0):
                        rate = i / max(time.monotonic() - start, 1e-9)
                        print(f"\r{i} poses, {rate:.1f}/s", end="", file=sys.stderr, flush=True)
                    yield answer

            with session:
                count = write_tum(args.out, poses())
    except (PoseError, ValueError) as err:
        print(f"\npepnet-client: {err}", file=sys.stderr)
        return 1
    stats = session.stats
    elapsed = time.monotonic() - start
    print(
        f"\r{count} poses in {elapsed:.1f} s ({count / max(elapsed, 1e-9):.1f}/s) -> {args.out}; "
        f"{errors} windows without a pose, {stats.reconnects} reconnects",
        file=sys.stderr,
    )
    return 0 if errors == 0 else 1


def windows(path: Path, n: int) -> Iterator[Window]:
    windower = Windower(n)
    for chunk in read_events(path):
        yield from windower.push(*chunk)


if __name__ == "__main__":
    sys.exit(main())
