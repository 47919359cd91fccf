"""The scene benchmark: scenes apart from paths in the simulator, survey paths, the references and
the benchmark's command line end to end on a toy scene."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pepnet.cli import app
from pepnet.model import scene_benchmark as sb
from pepnet.model.simulator import SimulationConfig
from pepnet.model.simulator.scenes import make_texture
from pepnet.model.simulator.simulate import Scene, recorded_scene
from pepnet.model.simulator.trajectories import make_motion


def test_scene_and_motion_seeds_are_apart():
    def scene(**seeds):
        return Scene(SimulationConfig(scene="shapes", motion="survey", duration_s=12.0, **seeds))

    base = scene(seed=0, scene_seed=3, motion_seed=1001)
    same_scene = scene(seed=5, scene_seed=3, motion_seed=2001)  # another path, other noise
    t = np.linspace(0, 12, 50)
    assert np.array_equal(base.texture.intensity, same_scene.texture.intensity)
    assert not np.allclose(base.motion.pose(t)[1], same_scene.motion.pose(t)[1])
    assert np.array_equal(base.motion.pose(t)[1], make_motion("survey", 12.0, 1001).pose(t)[1])
    assert not np.array_equal(base.texture.intensity, make_texture("shapes", 0).intensity)
    # --seed stays the shorthand for all three
    assert SimulationConfig(seed=9).seeds() == (9, 9, 9)
    assert SimulationConfig(seed=9, motion_seed=2).seeds() == (9, 2, 9)


@pytest.mark.parametrize("kind", ["rotation", "translation", "6dof"])
def test_the_recorded_kinds_keep_their_draws(kind):
    """The bundled model's sequence (shapes_6dof, seed 3) was simulated with one sinusoid per axis
    drawn in this order from the seed: the survey kind must not have changed the older kinds."""
    rng = np.random.default_rng([3, 7])
    rot = {"rotation": 1.0, "translation": 0.0, "6dof": 0.8}[kind]
    trans = {"rotation": 0.0, "translation": 1.0, "6dof": 0.8}[kind]
    rot_amp = rot * np.radians([14.0, 12.0, 30.0]) * rng.uniform(0.8, 1.0, 3)
    trans_amp = trans * np.array([0.25, 0.18, 0.15]) * rng.uniform(0.8, 1.0, 3)
    freq, phase = rng.uniform(0.12, 0.3, 6), rng.uniform(0, 2 * np.pi, 6)
    t = np.linspace(0, 10, 101)
    tau = t + (3.0 - 1) * t * t / (2 * 10.0)
    wave = np.sin(2 * np.pi * freq * tau[:, None] + phase) * np.concatenate([rot_amp, trans_amp])
    from scipy.spatial.transform import Rotation

    rotation, centre = make_motion(kind, 10.0, 3).pose(t)
    assert np.array_equal(centre, wave[:, 3:])
    assert np.allclose(rotation, Rotation.from_rotvec(wave[:, :3]).as_matrix(), atol=1e-15)


def test_survey_paths_cross_the_same_volume_at_varied_speed():
    t = np.arange(0, 12, 0.005)
    poses = [make_motion("survey", 12.0, s) for s in sb.get_scene("shapes").train_seeds]
    rates = [np.gradient(m.clock(t), t) for m in poses]
    assert min(r.min() for r in rates) < 0.6 and max(r.max() for r in rates) > 1.4  # slow and fast passes
    for m in poses:  # each path's own speed varies at least twofold (sweeps with turns on top)
        speed = np.linalg.norm(np.gradient(m.pose(t)[1], t, axis=0), axis=1)
        assert np.percentile(speed, 95) > 2 * np.percentile(speed, 5)
    centres = np.concatenate([m.pose(t)[1] for m in poses])
    quats = np.concatenate([m.quaternion(t) for m in poses])
    held = make_motion("survey", 12.0, 2001)
    centre, quat = held.pose(t)[1], held.quaternion(t)
    arg, distance = sb.pose_distance(centre, quat, centres, quats)
    # a held-out path passes near the training paths: nearer than to their mean, but never on them
    nearest = np.linalg.norm(centre - centres[arg], axis=1)
    constant = np.linalg.norm(centre - centres.mean(axis=0), axis=1)
    assert np.median(nearest) < 0.9 * np.median(constant)
    assert np.median(distance) > 0.01


def test_pose_distance_finds_the_nearest_pose():
    rng = np.random.default_rng(0)
    ref_t = rng.normal(size=(300, 3))
    ref_q = rng.normal(size=(300, 4))
    ref_q /= np.linalg.norm(ref_q, axis=1, keepdims=True)
    pick = rng.integers(0, 300, 40)
    arg, distance = sb.pose_distance(ref_t[pick], -ref_q[pick], ref_t, ref_q)  # -q is the same rotation
    assert np.array_equal(arg, pick) and np.allclose(distance, 0, atol=1e-6)
    query_t, query_q = ref_t[:5] + 0.01, ref_q[:5]
    _, distance = sb.pose_distance(query_t, query_q, ref_t, ref_q)

    def score(qt, qq, rt, rq):
        return np.linalg.norm(qt - rt) + 2 * np.arccos(min(1.0, abs(qq @ rq)))

    brute = [
        min(score(qt, qq, rt, rq) for rt, rq in zip(ref_t, ref_q, strict=True))
        for qt, qq in zip(query_t, query_q, strict=True)
    ]
    assert np.allclose(distance, brute, atol=1e-6)


def test_the_scene_benchmark_end_to_end(tmp_path):
    runner = CliRunner()
    scenes, out = tmp_path / "scenes", tmp_path / "runs"
    build = [
        "benchmark",
        "scene",
        "build",
        str(scenes),
        "--scene",
        "shapes",
        "--paths",
        "2",
        "--duration",
        "0.25",
    ]
    built = runner.invoke(
        app,
        build,
    )
    assert built.exit_code == 0, built.output
    manifest = json.loads((scenes / "shapes" / "scene.json").read_text())["paths"]
    assert set(manifest) == {"path-1001", "path-1002", "path-2001", "path-2002", "path-2003"}
    assert manifest["path-2001"] == {
        "texture": "shapes",
        "scene_seed": 3,
        "motion": "survey",
        "motion_seed": 2001,
        "duration_s": 0.25,
    }
    # the same texture along other paths: each simulation records its seeds
    recorded = [recorded_scene(scenes / "shapes" / p) for p in ("path-1001", "path-2001")]
    assert recorded == [
        {"texture": "shapes", "scene_seed": 3, "motion": "survey", "motion_seed": 1001},
        {"texture": "shapes", "scene_seed": 3, "motion": "survey", "motion_seed": 2001},
    ]
    mtime = (scenes / "shapes" / "path-1001" / "events.txt").stat().st_mtime_ns
    again = runner.invoke(
        app,
        build,
    )
    assert (
        again.exit_code == 0 and (scenes / "shapes" / "path-1001" / "events.txt").stat().st_mtime_ns == mtime
    )

    options = [
        "--scene",
        "shapes",
        "--paths",
        "2",
        "--windows-per-path",
        "16",
        "--epochs",
        "1",
        "--out",
        str(out),
    ]
    result = runner.invoke(app, ["benchmark", "scene", "run", str(scenes), *options, "--threads", "1"])
    assert result.exit_code == 0, result.output
    run = json.loads((out / "shapes" / "pepnet-tiny-k2-w16-e1-seed0" / "scene.json").read_text())
    assert set(run["held_out"]) == {"path-2001", "path-2002", "path-2003"}
    held = sb.held_out_windows([scenes / "shapes" / "path-2001"], 1024)[0]
    preds = np.load(out / "shapes" / "pepnet-tiny-k2-w16-e1-seed0" / "held_out.npz")
    assert preds["path-2001"].shape == (len(held.bounds), 6)
    assert run["held_out"]["path-2001"]["windows"] == len(held.bounds)
    # the windows are the stream's: consecutive windows of N + 1 events
    assert np.array_equal(held.bounds[1:, 0], held.bounds[:-1, 1])
    assert run["interpolation"]["median_translation_m"] > 0

    constant = json.loads((out / "shapes" / "constant-k2" / "scene.json").read_text())
    nearest = json.loads((out / "shapes" / "nearest-pose-k2" / "scene.json").read_text())
    # the lookup's error on a held-out window is at most its distance to the nearest training pose
    for name in run["held_out"]:
        distance = np.asarray(nearest["nearest_distance"][name])
        assert len(distance) == run["held_out"][name]["windows"]
        assert nearest["held_out"][name]["median_translation_m"] <= np.median(distance) + 1e-9
    assert constant["held_out"]["path-2001"]["windows"] == run["held_out"]["path-2001"]["windows"]

    report = runner.invoke(
        app, ["benchmark", "scene", "report", str(out), "--plots", str(tmp_path / "plots")]
    )
    assert report.exit_code == 0, report.output
    for row in ("pepnet-tiny-k2-w16-e1-seed0", "constant-k2", "nearest-pose-k2"):
        assert f"| {row} |" in report.output
    assert (tmp_path / "plots" / "distance_shapes_k2.png").stat().st_size > 10_000
    assert (tmp_path / "plots" / "curves_shapes_k2.png").stat().st_size > 10_000
    # the report scored the run with the SDKs' pose filter too: the same windows, far less jitter
    run = json.loads((out / "shapes" / "pepnet-tiny-k2-w16-e1-seed0" / "scene.json").read_text())
    for name, raw in run["jitter"].items():
        smooth = run["filtered"]["jitter"][name]
        assert smooth["true_step_m"] == raw["true_step_m"]
        assert smooth["step_m"] < 0.5 * raw["step_m"] and smooth["step_deg"] < 0.5 * raw["step_deg"]
        assert run["filtered"]["held_out"][name]["windows"] == run["held_out"][name]["windows"]

    # any checkpoint scores the same way (the bundled model's held-out figure in docs/RESULTS.md)
    best = out / "shapes" / "pepnet-tiny-k2-w16-e1-seed0" / "best.pt"
    from pepnet.model.checkpoint import load_checkpoint

    assert load_checkpoint(best).data_summary["scene"] == {
        "texture": "shapes",
        "scene_seed": 3,
        "paths": [{"motion": "survey", "motion_seed": 1001}, {"motion": "survey", "motion_seed": 1002}],
    }
    scored = runner.invoke(app, ["benchmark", "scene", "score", str(best), "--scenes", str(scenes)])
    assert scored.exit_code == 0, scored.output
    assert json.loads(scored.output)["mean"] == run["mean"]
    assert json.loads(scored.output)["filtered"]["mean"] == run["filtered"]["mean"]

    bad = runner.invoke(app, ["benchmark", "scene", "run", str(scenes), "--paths", "17", "--out", str(out)])
    assert bad.exit_code == 2 and "paths" in bad.output
    unbuilt = runner.invoke(
        app, ["benchmark", "scene", "run", str(scenes), "--paths", "3", "--out", str(out)]
    )
    assert unbuilt.exit_code == 2 and "path-1003" in unbuilt.output
    other = runner.invoke(
        app, ["benchmark", "scene", "run", str(scenes), "--scene", "forest", "--out", str(out)]
    )
    assert other.exit_code == 2 and "scene" in other.output


def test_the_model_file_names_its_scene_by_the_simulator_seeds():
    from pepnet.export.onnx_export import scene

    paths = [{"motion": "survey", "motion_seed": 1001}, {"motion": "survey", "motion_seed": 1002}]
    several_paths = {"sequences": [{"name": "path-1001"}, {"name": "path-1002"}], "scene": None}
    several_paths["scene"] = {"texture": "shapes", "scene_seed": 3, "paths": paths}
    assert scene(several_paths) == {"scene": "shapes", "scene_seed": 3}
    one_recording = {"sequences": [{"name": "shapes_6dof"}], "scene": None}
    assert scene(one_recording) == {"scene": "shapes_6dof"}
    assert scene({"sequences": [{"name": "a"}, {"name": "b"}], "scene": None}) == {"scene": ""}
