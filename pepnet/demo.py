"""`pepnet demo`: the whole system in one command, for a newcomer.

It starts `pepnet serve` with the bundled model, simulates the start of a path
through the model's scene that the model never saw (the scene by the seeds its
metadata records, a held-out path of the scene benchmark, model/scene_benchmark.py),
streams its events through the Python SDK (pepnet-client: its windower, a
resumable gRPC stream and its pose filter), and compares each pose with the
simulator's ground truth at the window's last event. It prints the median
errors of the raw and of the filtered poses and the poses per second, and
writes the poses (TUM lines) and a PNG of the predicted against the true
translation and rotation.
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


def unseen_path(metadata: Any) -> tuple[str, int, int]:
    """The model's scene (texture, scene seed) and a held-out path's motion seed: one the scene
    benchmark never trains on, checked against the paths the model's metadata says it learnt from."""
    from pepnet.model.scene_benchmark import SCENES

    if metadata.scene_seed is None:
        raise ValueError(
            "model: its metadata names no simulated scene (pepnet.scene_seed); the demo needs one"
        )
    spec = next(
        (s for s in SCENES if (s.texture, s.scene_seed) == (metadata.scene, metadata.scene_seed)), None
    )
    held_out = spec.held_out_seeds if spec else (2001,)
    trained = {p["motion_seed"] for p in (metadata.training_data.get("scene") or {}).get("paths", [])}
    motion_seed = next(s for s in held_out if s not in trained)
    return metadata.scene, metadata.scene_seed, motion_seed


def simulate_start(texture: str, scene_seed: int, motion_seed: int, windows: int, n: int) -> Any:
    """The first `windows` windows' worth of events of a survey path and its ground truth, as
    `pepnet benchmark scene build` simulates the path (the full path's recipe: the trajectory
    depends on the duration), stopped as soon as there are enough events."""
    from pepnet.model.data.types import Sequence
    from pepnet.model.scene_benchmark import MOTION, PATH_DURATION_S
    from pepnet.model.simulator.simulate import SimulationConfig, simulate

    config = SimulationConfig(
        scene=texture, motion=MOTION, duration_s=PATH_DURATION_S, seed=motion_seed, scene_seed=scene_seed
    )
    sim = simulate(config, progress=False, max_events=windows * (n + 1))
    return Sequence(f"path-{motion_seed}", sim.events, sim.trajectory, sim.calib)


def run(out: Path, *, windows: int = 400, model: Path = MODEL, threads: int = 1) -> dict[str, Any]:
    try:
        from pepnet_client import Pose, PoseClient, PoseFilter, Windower
        from pepnet_client.files import write_tum
    except ImportError:
        raise RuntimeError(
            "the demo streams through the Python SDK: pip install ./clients/python (`make demo` does)"
        ) from None
    from pepnet.export.metadata import read_metadata
    from pepnet.model.data.windows import label_windows
    from pepnet.model.metrics import rotation_errors_deg, translation_errors

    metadata = read_metadata(model)
    n = metadata.num_points
    texture, scene_seed, motion_seed = unseen_path(metadata)
    print(f"starting `pepnet serve --model {model.name}` ...", flush=True)
    server = ServeProcess(
        "--model", str(model), "--threads", str(threads), env={"PEPNET_ACCESS_LOG": "false"}
    )
    try:
        print(
            f"simulating {windows} windows of a path the model never saw: scene {texture} (scene seed "
            f"{scene_seed}), survey path of motion seed {motion_seed} ...",
            flush=True,
        )
        started = time.monotonic()
        sequence = simulate_start(texture, scene_seed, motion_seed, windows, n)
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

    smoother = PoseFilter()
    filtered = [smoother.apply(p) for p in poses]  # in stream order, as an app would
    bounds = np.array([[i * (n + 1), (i + 1) * (n + 1)] for i in range(len(poses))], dtype=np.int64)
    labels = label_windows(sequence, bounds, use_cache=False)
    assert [p.timestamp_us for p in poses] == labels.t_end.tolist()
    result: dict[str, Any] = {
        "scene": texture,
        "scene_seed": scene_seed,
        "motion_seed": motion_seed,
        "windows": len(poses),
        "poses_per_s": len(poses) / elapsed,
    }
    for name, these in (("raw", poses), ("filtered", filtered)):
        t_err = translation_errors(np.array([p.translation for p in these]), labels.translation)
        r_err = rotation_errors_deg(np.array([p.quaternion for p in these]), labels.quaternion)
        result[name] = {
            "median_translation_m": float(np.median(t_err)),
            "median_rotation_deg": float(np.median(r_err)),
        }
    out.mkdir(parents=True, exist_ok=True)
    write_tum(out / "poses.txt", poses)
    write_tum(out / "poses-filtered.txt", filtered)
    plot(
        out / "trajectory.png", labels, poses, filtered, f"{texture} scene, unseen path {motion_seed}", result
    )
    (out / "demo.json").write_text(json.dumps(result, indent=2) + "\n")
    raw, smooth = result["raw"], result["filtered"]
    print(
        f"{len(poses)} windows of {n + 1} events on a path the model never saw: median error "
        f"{raw['median_translation_m']:.3f} m, {raw['median_rotation_deg']:.2f} deg raw; "
        f"{smooth['median_translation_m']:.3f} m, {smooth['median_rotation_deg']:.2f} deg filtered; "
        f"{result['poses_per_s']:.1f} poses/s over gRPC ({metadata.variant}, {threads} thread)"
    )
    print(
        f"wrote {out / 'trajectory.png'}, {out / 'poses.txt'} and poses-filtered.txt (TUM), "
        f"{out / 'demo.json'}"
    )
    return result


def plot(path: Path, labels: Any, raw: list, filtered: list, name: str, result: dict) -> None:
    """Top view, then x, y, z (m) and the rotation as extrinsic xyz Euler angles (deg) against time:
    the truth, the raw poses and the filtered poses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.spatial.transform import Rotation

    def degrees(q: np.ndarray) -> np.ndarray:  # unwrapped, so a turn through 180 deg stays a line
        return np.degrees(np.unwrap(Rotation.from_quat(q).as_euler("xyz"), axis=0))

    seconds = labels.t_end / 1e6
    series = {
        "true": (labels.translation, degrees(labels.quaternion), {"color": "k", "ls": "-", "lw": 1.2}),
        "raw": (
            np.array([p.translation for p in raw]),
            degrees(np.array([p.quaternion for p in raw])),
            {"color": "tab:red", "ls": "none", "marker": ".", "ms": 2, "alpha": 0.6},
        ),
        "filtered": (
            np.array([p.translation for p in filtered]),
            degrees(np.array([p.quaternion for p in filtered])),
            {"color": "tab:blue", "ls": "-", "lw": 1.0},
        ),
    }
    fig, axes = plt.subplots(2, 4, figsize=(16, 7), gridspec_kw={"width_ratios": [1.3, 1, 1, 1]})
    for label, (xyz, _, style) in series.items():
        axes[0, 0].plot(xyz[:, 0], xyz[:, 1], label=label, **style)
    axes[0, 0].set(xlabel="x (m)", ylabel="y (m)", title="top view")
    axes[0, 0].axis("equal")
    axes[0, 0].legend()
    errors = np.array(
        [[r["median_translation_m"], r["median_rotation_deg"]] for r in (result["raw"], result["filtered"])]
    )
    axes[1, 0].bar(["raw m", "filtered m"], errors[:, 0] * 100, color=["tab:red", "tab:blue"])
    axes[1, 0].set(ylabel="median error (cm)", title="median errors")
    twin = axes[1, 0].twinx()
    twin.bar(["raw deg", "filtered deg"], errors[:, 1], color=["tab:red", "tab:blue"], alpha=0.5)
    twin.set(ylabel="median error (deg)")
    for k in range(3):
        for xyz, euler, style in series.values():
            axes[0, k + 1].plot(seconds, xyz[:, k], **style)
            axes[1, k + 1].plot(seconds, euler[:, k], **style)
        axes[0, k + 1].set(xlabel="t (s)", ylabel=f"{'xyz'[k]} (m)")
        axes[1, k + 1].set(xlabel="t (s)", ylabel=f"rotation about {'xyz'[k]} (deg)")
    raw_e, smooth_e = result["raw"], result["filtered"]
    fig.suptitle(
        f"{name}: median {raw_e['median_translation_m']:.3f} m, {raw_e['median_rotation_deg']:.2f} deg raw; "
        f"{smooth_e['median_translation_m']:.3f} m, {smooth_e['median_rotation_deg']:.2f} deg filtered; "
        f"{result['poses_per_s']:.1f} poses/s"
    )
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)
