"""`pepnet demo`: the whole system in one command, for a newcomer.

It starts `pepnet serve` with the bundled model, simulates the start of one of
the benchmark sequences the bundled model was trained on (the same scene,
motion and seed as `pepnet benchmark build`, so the same trajectory), streams
its events through the Python SDK (pepnet-client: its windower and a resumable
gRPC stream), and compares each pose with the simulator's ground truth at the
window's last event. It prints the median errors and the poses per second, and
writes the poses (TUM lines) and a PNG of the predicted against the true
trajectory.
"""

from __future__ import annotations

import itertools
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from pepnet.launcher import ServeProcess

ASSETS = Path(__file__).resolve().parent / "assets"
MODEL = ASSETS / "pepnet-tiny.onnx"


def simulate_start(scene: str, motion: str, windows: int, n: int) -> Any:
    """The first `windows` windows' worth of events of a benchmark sequence, and its ground truth.
    The simulator's loop runs only as long as needed, on the benchmark's full-length recipe (the
    trajectory depends on the duration), so this takes seconds, not the full sequence's minute."""
    from scipy.spatial.transform import Rotation

    from pepnet.model.benchmark import DURATION_S, SEQUENCES
    from pepnet.model.data.types import Events, Sequence, Trajectory
    from pepnet.model.simulator.esim import EventGenerator
    from pepnet.model.simulator.simulate import GROUNDTRUTH_HZ, SENSOR, Scene, SimulationConfig

    recipe = next((s for s in SEQUENCES if s.scene == scene and s.motion == motion), None)
    if recipe is None:
        raise ValueError(
            f"scene, motion: the benchmark has {[s.name for s in SEQUENCES]}, not {scene}_{motion}"
        )
    config = SimulationConfig(scene=scene, motion=motion, duration_s=DURATION_S, seed=recipe.seed)
    world = Scene(config)
    end_us = config.duration_s * 1e6
    t = 0.0
    rng = np.random.default_rng([config.seed, 1])
    generator = EventGenerator(config.events, world.log_image(t), t, rng)
    chunks, total, needed = [], 0, windows * (n + 1)
    while t < end_us and total < needed:
        t_next = t + min(world.next_step(t), end_us - t)
        ts, pix, pol = generator.step(world.log_image(t_next), t_next)
        if len(ts):
            chunks.append(Events(np.round(ts).astype(np.int64), pix % SENSOR[0], pix // SENSOR[0], pol))
            total += len(ts)
        t = t_next
    events = Events.concatenate(chunks)
    gt_t = np.arange(0, round(t) + 1_000_000 // GROUNDTRUTH_HZ, 1_000_000 // GROUNDTRUTH_HZ, dtype=np.int64)
    rotation, centre = world.motion.pose(gt_t * 1e-6)
    trajectory = Trajectory(gt_t, centre, Rotation.from_matrix(rotation).as_quat())
    return Sequence(recipe.name, events, trajectory, world.calib)


def run(
    out: Path,
    *,
    scene: str = "shapes",
    motion: str = "6dof",
    windows: int = 400,
    model: Path = MODEL,
    threads: int = 1,
) -> dict[str, float]:
    try:
        from pepnet_client import Pose, PoseClient, Windower
        from pepnet_client.files import write_tum
    except ImportError:
        raise RuntimeError(
            "the demo streams through the Python SDK: pip install ./clients/python (`make demo` does)"
        ) from None
    from pepnet.export.metadata import read_metadata
    from pepnet.model.data.windows import label_windows
    from pepnet.model.metrics import rotation_errors_deg, translation_errors

    n = read_metadata(model).num_points
    print(f"starting `pepnet serve --model {model.name}` ...", flush=True)
    server = ServeProcess(
        "--model", str(model), "--threads", str(threads), env={"PEPNET_ACCESS_LOG": "false"}
    )
    try:
        print(
            f"simulating the start of the benchmark sequence {scene}_{motion} ({windows} windows) ...",
            flush=True,
        )
        started = time.monotonic()
        sequence = simulate_start(scene, motion, windows, n)
        ev = sequence.events
        print(
            f"  {len(ev):,} events over {ev.t[-1] / 1e6:.2f} s in {time.monotonic() - started:.1f} s",
            flush=True,
        )
        url, target = server.urls()
        print(f"server ready: gRPC {target}, REST {url}", flush=True)

        def chunks():  # the camera: 10 ms of events at a time
            step = 10_000
            edges = np.searchsorted(ev.t, np.arange(0, int(ev.t[-1]) + step, step))
            for a, b in itertools.pairwise(edges):
                if b > a:
                    yield ev.t[a:b], ev.x[a:b], ev.y[a:b], ev.p[a:b]

        poses: list[Pose] = []
        with PoseClient(grpc_target=target, timeout_s=60) as client:
            assert client.model_info().num_points == n
            windower = Windower(n)

            def stream():
                for chunk in chunks():
                    for w in windower.push(*chunk):
                        if w.seq < windows:
                            yield w

            started = time.monotonic()
            with client.stream(stream(), max_in_flight=32) as session:
                for answer in session:
                    if not isinstance(answer, Pose):
                        raise RuntimeError(f"window {answer.seq}: {answer.message}")
                    poses.append(answer)
                    if len(poses) % 50 == 0:
                        rate = len(poses) / (time.monotonic() - started)
                        print(f"\r  {len(poses)} poses, {rate:.1f}/s", end="", flush=True)
            elapsed = time.monotonic() - started
        print()
    finally:
        server.stop()

    bounds = np.array([[i * (n + 1), (i + 1) * (n + 1)] for i in range(len(poses))], dtype=np.int64)
    labels = label_windows(sequence, bounds, use_cache=False)
    pred_t = np.array([p.translation for p in poses])
    pred_q = np.array([p.quaternion for p in poses])
    assert [p.timestamp_us for p in poses] == labels.t_end.tolist()
    t_err = translation_errors(pred_t, labels.translation)
    r_err = rotation_errors_deg(pred_q, labels.quaternion)
    result = {
        "windows": len(poses),
        "median_translation_m": float(np.median(t_err)),
        "median_rotation_deg": float(np.median(r_err)),
        "poses_per_s": len(poses) / elapsed,
    }
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "poses.txt", poses)
    plot(out / "trajectory.png", labels.t_end, pred_t, labels.translation, f"{scene}_{motion}", result)
    (out / "demo.json").write_text(json.dumps(result, indent=2) + "\n")
    print(
        f"{len(poses)} windows of {n + 1} events: median error {result['median_translation_m']:.3f} m, "
        f"{result['median_rotation_deg']:.2f} deg; {result['poses_per_s']:.1f} poses/s over gRPC "
        f"(PEPNet-tiny, {threads} thread)"
    )
    print(f"wrote {out / 'trajectory.png'}, {out / 'poses.txt'} (TUM), {out / 'demo.json'}")
    return result


def plot(path: Path, t_us: np.ndarray, pred: np.ndarray, true: np.ndarray, name: str, result: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(16, 3.8), gridspec_kw={"width_ratios": [1.3, 1, 1, 1]})
    axes[0].plot(true[:, 0], true[:, 1], "k-", label="true")
    axes[0].plot(pred[:, 0], pred[:, 1], ".", color="tab:red", ms=3, label="predicted")
    axes[0].set(xlabel="x (m)", ylabel="y (m)", title=f"{name}: top view")
    axes[0].axis("equal")
    axes[0].legend()
    seconds = t_us / 1e6
    for k, ax in enumerate(axes[1:]):
        ax.plot(seconds, true[:, k], "k-", label="true")
        ax.plot(seconds, pred[:, k], ".", color="tab:red", ms=3, label="predicted")
        ax.set(xlabel="t (s)", ylabel=f"{'xyz'[k]} (m)")
    fig.suptitle(
        f"PEPNet-tiny over gRPC: median {result['median_translation_m']:.3f} m, "
        f"{result['median_rotation_deg']:.2f} deg, {result['poses_per_s']:.1f} poses/s"
    )
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
