"""The simulation loop: adaptive time steps, render, events; and the IJRR-layout sequence it writes.

Time steps adapt to the motion: before each step the image velocity is measured
on a grid of pixels (their plane points projected at t and t + h), and the step
is sized so that no pixel moves more than `max_step_px` (about one pixel, as
ESIM requires) before the next sample. A still camera takes long steps and
gives no events.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from pepnet.files import write_bytes_atomic
from pepnet.model.data.ijrr import write_calib, write_events, write_groundtruth
from pepnet.model.data.types import Calibration, Events, Trajectory
from pepnet.model.simulator.camera import DAVIS240C, SENSOR, pixel_rays, project
from pepnet.model.simulator.esim import EventGenerator, EventModel
from pepnet.model.simulator.render import plane_points, render
from pepnet.model.simulator.scenes import make_texture
from pepnet.model.simulator.trajectories import make_motion

GROUNDTRUTH_HZ = 200


@dataclass(frozen=True)
class SimulationConfig:
    scene: str = "shapes"  # "shapes" or "poster"
    motion: str = "6dof"  # "rotation", "translation", "6dof", "survey" or "static"
    duration_s: float = 10.0
    seed: int = 0  # the shorthand: seeds whichever of the three below is None
    scene_seed: int | None = None  # the texture (and so the scene's geometry)
    motion_seed: int | None = None  # the trajectory
    noise_seed: int | None = None  # the event model's draws (threshold mismatch, background activity)
    depth: float = 1.2  # metres from the camera's rest position to the plane
    speedup: float = 3.0  # how much faster the motion is at the end than at the start
    max_step_px: float = 1.0  # largest image motion between two rendered samples
    max_dt_us: float = 5000.0  # longest step (a still camera)
    distortion: bool = True  # the DAVIS 240C's lens distortion (calib.txt then carries it)
    events: EventModel = field(default_factory=EventModel)

    def seeds(self) -> tuple[int, int, int]:
        """The scene's, the motion's and the noise's seeds."""
        pick = (self.scene_seed, self.motion_seed, self.noise_seed)
        return tuple(self.seed if s is None else s for s in pick)  # type: ignore[return-value]


@dataclass
class Simulation:
    config: SimulationConfig
    events: Events
    trajectory: Trajectory  # 200 Hz ground truth
    calib: Calibration
    sample_times_us: npt.NDArray[np.float64]  # the rendered samples' times
    seconds: float  # wall-clock time it took


class Scene:
    """Texture, camera rays and motion of one simulation, and what the camera sees at a time."""

    def __init__(self, config: SimulationConfig) -> None:
        self.config = config
        c = DAVIS240C
        self.calib = c if config.distortion else Calibration(c.fx, c.fy, c.cx, c.cy)
        scene_seed, motion_seed, _ = config.seeds()
        self.texture = make_texture(config.scene, scene_seed)
        self.motion = make_motion(config.motion, config.duration_s, motion_seed, config.speedup)
        self.rays = pixel_rays(self.calib, SENSOR)  # [3, P]
        width, height = SENSOR
        grid = np.add.outer(np.arange(0, height, 6) * width, np.arange(0, width, 6)).ravel()
        corners = [0, width - 1, (height - 1) * width, height * width - 1]
        self.probe = self.rays[:, np.r_[grid, corners]]  # rays where the image velocity is measured

    def log_image(self, t_us: float) -> npt.NDArray[np.float64]:
        rotation, centre = self.motion.pose(t_us * 1e-6)
        intensity = render(self.texture, self.rays, rotation[0], centre[0], self.config.depth)
        return np.log(intensity + self.config.events.eps)

    def displacement(self, t_us: float, dt_us: float) -> float:
        """Largest image motion (px) of the probe pixels' scene points from t to t + dt."""
        (r0, r1), (c0, c1) = self.motion.pose(np.array([t_us, t_us + dt_us]) * 1e-6)
        xy = plane_points(self.probe, r0, c0, self.config.depth)
        world = np.vstack([xy, np.full(xy.shape[1], self.config.depth)])  # [3, P]
        u0, v0 = project(r0.T @ (world - c0[:, None]), self.calib)
        u1, v1 = project(r1.T @ (world - c1[:, None]), self.calib)
        return float(np.hypot(u1 - u0, v1 - v0).max())

    def next_step(self, t_us: float) -> float:
        """A step (us) over which no probe pixel moves more than max_step_px."""
        cfg = self.config
        probe = 100.0  # us: short enough to measure the velocity, long enough to be above rounding
        speed = self.displacement(t_us, probe) / probe  # px / us
        dt = cfg.max_dt_us if speed * cfg.max_dt_us <= cfg.max_step_px else cfg.max_step_px / speed
        # The motion speeds up: check the whole step and shrink it until it holds.
        while dt > 1.0 and self.displacement(t_us, dt) > cfg.max_step_px:
            dt *= 0.7
        return dt


def simulate(config: SimulationConfig, progress: bool = True, max_events: int | None = None) -> Simulation:
    """Run the simulator in memory; with max_events, stop once that many events are out (the start
    of the sequence the full recipe gives: the trajectory depends on the duration, not on the stop)."""
    from tqdm import tqdm

    started = time.perf_counter()
    scene = Scene(config)
    end_us = config.duration_s * 1e6
    t = 0.0
    noise = np.random.default_rng([config.seeds()[2], 1])
    generator = EventGenerator(config.events, scene.log_image(t), t, noise)
    width = SENSOR[0]
    chunks: list[Events] = []
    samples = [t]
    total = 0
    with tqdm(total=round(end_us / 1000), unit="ms", disable=not progress, desc="simulating") as bar:
        while t < end_us and (max_events is None or total < max_events):
            dt = min(scene.next_step(t), end_us - t)
            t_next = t + dt
            ts, pix, pol = generator.step(scene.log_image(t_next), t_next)
            if len(ts):
                chunks.append(Events(np.round(ts).astype(np.int64), pix % width, pix // width, pol))
                total += len(ts)
            bar.update(round(t_next / 1000) - round(t / 1000))
            bar.set_postfix(events=f"{total:,}", refresh=False)
            t = t_next
            samples.append(t)
    empty = Events(
        np.zeros(0, np.int64), np.zeros(0, np.uint16), np.zeros(0, np.uint16), np.zeros(0, np.uint8)
    )
    events = Events.concatenate(chunks) if chunks else empty
    step_us = 1_000_000 // GROUNDTRUTH_HZ
    gt_t = np.arange(0, round(t) + (step_us if t < end_us else 1), step_us, dtype=np.int64)
    rotation, centre = scene.motion.pose(gt_t * 1e-6)
    from scipy.spatial.transform import Rotation

    trajectory = Trajectory(gt_t, centre, Rotation.from_matrix(rotation).as_quat())
    return Simulation(
        config, events, trajectory, scene.calib, np.array(samples), time.perf_counter() - started
    )


def write_sequence(sim: Simulation, out_dir: str | Path) -> Path:
    """events.txt, groundtruth.txt, calib.txt (the IJRR layout) and simulation.json (the recipe)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_events(out / "events.txt", sim.events)
    write_groundtruth(out / "groundtruth.txt", sim.trajectory)
    write_calib(out / "calib.txt", sim.calib)
    recipe = {
        "config": asdict(sim.config),
        "events": len(sim.events),
        "samples": len(sim.sample_times_us),
        "wall_seconds": round(sim.seconds, 2),
    }
    write_bytes_atomic(out / "simulation.json", (json.dumps(recipe, indent=2) + "\n").encode())
    return out


def recorded_scene(sequence_dir: str | Path) -> dict | None:
    """What a simulated sequence shows, by the simulator's own names (from its simulation.json):
    {"texture", "scene_seed", "motion", "motion_seed"}; None for a recording."""
    path = Path(sequence_dir) / "simulation.json"
    if not path.is_file():
        return None
    config = SimulationConfig(
        **{k: v for k, v in json.loads(path.read_text())["config"].items() if k != "events"}
    )
    scene_seed, motion_seed, _ = config.seeds()
    return {
        "texture": config.scene,
        "scene_seed": scene_seed,
        "motion": config.motion,
        "motion_seed": motion_seed,
    }


def simulate_sequence(
    out_dir: str | Path,
    scene: str = "shapes",
    motion: str = "6dof",
    duration_s: float = 10.0,
    seed: int = 0,
    *,
    progress: bool = True,
    events: EventModel | None = None,
    **options: Any,
) -> Path:
    """Simulate one sequence and write it in the IJRR layout to out_dir; returns out_dir.

    options: the other fields of SimulationConfig (scene_seed, motion_seed, noise_seed, depth, speedup, ...).
    """
    config = replace(
        SimulationConfig(), scene=scene, motion=motion, duration_s=duration_s, seed=seed, **options
    )
    if events is not None:
        config = replace(config, events=events)
    return write_sequence(simulate(config, progress=progress), out_dir)
