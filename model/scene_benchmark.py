"""The scene benchmark: relocalisation on paths the model has never seen (docs/RESULTS.md).

The paper's protocol (model/protocol.py) trains and tests on windows of one
trajectory, so its test windows lie between training windows 5 ms apart: it
measures interpolation along the path. Users walk new paths through a room they
mapped. Here a scene is a texture (the simulator's scene seed), walked along
several "survey" paths (motion seeds): K of them train (and validate on a random
tenth of their windows), others are held out whole and score the model.

Beside the networks, on the same held-out windows:
- "constant": the mean training pose;
- "nearest-pose": the training window whose true pose is closest to the
  held-out window's true pose (m + rad, the paper's Fig. 1 score): what an ideal
  image-retrieval relocaliser would return from the training set. A network
  that does not beat it has only learnt a lookup.

`pepnet benchmark scene build DIR` simulates the paths; `pepnet benchmark scene
run DIR ...` trains and scores; results go to OUT/<scene>/<run name>/.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pepnet.files import write_bytes_atomic
from pepnet.model.data.types import Sequence
from pepnet.model.data.windows import WindowLabels, cut, label_windows
from pepnet.model.metrics import WindowErrors, euler_to_quaternion, mean_of_medians, rotation_errors_deg

MANIFEST = "scene.json"  # per scene folder: the recipe of each path built
PATH_DURATION_S = 12.0  # seconds per path
MOTION = "survey"


@dataclass(frozen=True)
class SceneSpec:
    name: str
    texture: str  # the simulator's scene kind: shapes or poster
    scene_seed: int
    train_seeds: tuple[int, ...]  # motion seeds of the paths a model may learn from (the first K)
    held_out_seeds: tuple[int, ...]  # motion seeds of the paths that score it

    def path_name(self, motion_seed: int) -> str:
        return f"path-{motion_seed}"


# The bundled model's scene is the texture of the paper-protocol sequence shapes_6dof (seed 3).
SCENES = (
    SceneSpec("shapes", "shapes", 3, tuple(range(1001, 1017)), (2001, 2002, 2003)),
    SceneSpec("poster", "poster", 13, tuple(range(1001, 1017)), (2001, 2002, 2003)),
)


def get_scene(name: str) -> SceneSpec:
    for s in SCENES:
        if s.name == name:
            return s
    raise ValueError(f"scene: must be one of {[s.name for s in SCENES]}, got {name!r}")


def build(
    out_dir: str | Path,
    scenes: list[str] | None = None,
    train_paths: int | None = None,
    duration_s: float = PATH_DURATION_S,
    only: list[int] | None = None,
) -> list[Path]:
    """Simulate the paths of the scenes (all, or those named; the first train_paths training paths)
    into out_dir/<scene>/path-<motion seed>/; returns their folders. A path whose folder exists with
    the same recipe in its scene's manifest is kept, so an interrupted build resumes, and scenes (or
    some paths of a scene: `only` these motion seeds) can be built by processes of their own."""
    from pepnet.model.simulator.simulate import simulate_sequence

    paths = []
    for spec in [get_scene(n) for n in scenes] if scenes else SCENES:
        root = Path(out_dir) / spec.name
        root.mkdir(parents=True, exist_ok=True)
        manifest_path = root / MANIFEST
        known = json.loads(manifest_path.read_text())["paths"] if manifest_path.is_file() else {}
        for motion_seed in spec.train_seeds[:train_paths] + spec.held_out_seeds:
            if only is not None and motion_seed not in only:
                continue
            key = spec.path_name(motion_seed)
            folder = root / key
            recipe = {
                "texture": spec.texture,
                "scene_seed": spec.scene_seed,
                "motion": MOTION,
                "motion_seed": motion_seed,
                "duration_s": duration_s,
            }
            if known.get(key) != recipe or not (folder / "events.txt").is_file():
                simulate_sequence(
                    folder,
                    spec.texture,
                    MOTION,
                    duration_s,
                    seed=motion_seed,  # the noise follows the path
                    scene_seed=spec.scene_seed,
                    motion_seed=motion_seed,
                    progress=False,
                )
                # re-read: another process may be building other paths of the scene
                known = json.loads(manifest_path.read_text())["paths"] if manifest_path.is_file() else {}
                known[key] = recipe
                write_bytes_atomic(manifest_path, json.dumps({"paths": known}, indent=2).encode())
            paths.append(folder)
    return paths


def scene_paths(root: str | Path, spec: SceneSpec, train_paths: int) -> tuple[list[Path], list[Path]]:
    """The first train_paths training paths and the held-out paths of a built scene."""
    root = Path(root) / spec.name
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise ValueError(f"scenes: {root} has no {MANIFEST}; run `pepnet benchmark scene build` first")
    if not 1 <= train_paths <= len(spec.train_seeds):
        raise ValueError(f"paths: must be between 1 and {len(spec.train_seeds)}, got {train_paths}")
    known = json.loads(manifest_path.read_text())["paths"]

    def folder(seed: int) -> Path:
        key = spec.path_name(seed)
        if key not in known:
            raise ValueError(f"scenes: {root} lacks {key}; build it with --paths {train_paths}")
        return root / key

    return [folder(s) for s in spec.train_seeds[:train_paths]], [folder(s) for s in spec.held_out_seeds]


REFERENCES = ("constant", "nearest-pose")


@dataclass(frozen=True)
class RunSpec:
    """One training run of the scene benchmark: a model trained on the first `paths` training paths."""

    model: str = "pepnet-tiny"
    paths: int = 16  # K: training paths
    windows_per_path: int | None = 400  # pose windows per path, evenly spaced (None: all, 200 Hz)
    epochs: int = 10
    init_seed: int = 0  # the run-to-run spread
    jitter: float = 0.0  # augmentation: noise on the training points' normalised coordinates
    sampling: str = "fixed"  # augmentation: "random" draws N of the N + 1 events every epoch

    @property
    def name(self) -> str:
        windows = "all" if self.windows_per_path is None else self.windows_per_path
        parts = [self.model, f"k{self.paths}", f"w{windows}", f"e{self.epochs}"]
        if self.jitter:
            parts.append(f"jitter{self.jitter:g}")
        if self.sampling != "fixed":
            parts.append(self.sampling)
        return "-".join([*parts, f"seed{self.init_seed}"])


@dataclass
class HeldOut:
    """A held-out path's windows as a user's stream cuts them, and their true poses."""

    name: str
    sequence: Sequence
    bounds: np.ndarray  # [W, 2]
    labels: WindowLabels


def held_out_windows(paths: list[Path], num_points: int) -> list[HeldOut]:
    """The held-out paths cut by the service's rule (consecutive windows of N + 1 events, as the SDKs
    stream them), each window labelled with the true pose at its last event."""
    from pepnet.model.data.ijrr import load_sequence
    from pepnet.model.train import _take

    out = []
    for path in paths:
        seq = load_sequence(path)
        bounds = cut(seq, num_points, "stream")
        labels = label_windows(seq, bounds)
        keep = np.flatnonzero(labels.valid)
        out.append(HeldOut(path.name, seq, bounds[keep], _take(labels, keep)))
    return out


def predict_held_out(checkpoint: str | Path, held: list[HeldOut]) -> list[np.ndarray]:
    """The checkpoint's predictions [W, 6] (translation m, Euler rad) on each held-out path's windows."""
    from pepnet.model.checkpoint import load_checkpoint
    from pepnet.model.evaluate import predict
    from pepnet.model.train import SequenceSplit, attach_samples, window_dataset

    ckpt = load_checkpoint(checkpoint)
    network = ckpt.build_model()
    preds = []
    for h in held:
        everything = np.arange(len(h.bounds))
        empty = np.zeros(0, np.int64)
        split = SequenceSplit(h.name, "", h.sequence, h.bounds, h.labels, empty, empty, everything)  # type: ignore[arg-type]
        attach_samples(network, [split])
        dataset = window_dataset(network, split, "test", training=False, seed=0)
        pred, idx = predict(network, dataset, ckpt.label_stats)
        assert np.array_equal(idx, everything)  # in window order, which is time order
        preds.append(pred)
    return preds


def pose_distance(
    translation: np.ndarray, quaternion: np.ndarray, ref_translation: np.ndarray, ref_quaternion: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """For each pose [Q], the reference pose [R] nearest in m + rad: its index [Q] and distance [Q]."""
    best = np.full(len(translation), np.inf)
    arg = np.zeros(len(translation), np.int64)
    for first in range(0, len(translation), 256):  # [256, R] at a time
        t, q = translation[first : first + 256], quaternion[first : first + 256]
        metres = np.linalg.norm(t[:, None, :] - ref_translation[None], axis=-1)
        radians = 2 * np.arccos(np.clip(np.abs(q @ ref_quaternion.T), 0.0, 1.0))
        score = metres + radians
        arg[first : first + 256] = score.argmin(axis=1)
        best[first : first + 256] = score.min(axis=1)
    return arg, best


def errors_of(pred: np.ndarray, labels: WindowLabels) -> WindowErrors:
    return WindowErrors.compute(pred, labels.translation, labels.quaternion, labels.euler)


def steps(translation: np.ndarray, quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Window-to-window change of a pose sequence: metres [W - 1] and degrees [W - 1]."""
    metres = np.linalg.norm(np.diff(translation, axis=0), axis=1)
    return metres, rotation_errors_deg(quaternion[1:], quaternion[:-1])


def jitter(pred: np.ndarray, labels: WindowLabels) -> dict[str, float]:
    """Median window-to-window change of the predicted poses against the true motion's (as ratios)."""
    pm, pd = steps(pred[:, :3], euler_to_quaternion(pred[:, 3:]))
    tm, td = steps(labels.translation, labels.quaternion)
    return {
        "step_m": float(np.median(pm)),
        "step_deg": float(np.median(pd)),
        "true_step_m": float(np.median(tm)),
        "true_step_deg": float(np.median(td)),
        "ratio_m": float(np.median(pm) / max(np.median(tm), 1e-12)),
        "ratio_deg": float(np.median(pd) / max(np.median(td), 1e-12)),
    }


def smoothed(pred: np.ndarray, labels: WindowLabels, **params: float) -> np.ndarray:
    """The predictions [W, 6] after the SDKs' pose filter (pepnet/filter.py) run over them in stream
    order, timed by each window's last event as a client's poses are."""
    from scipy.spatial.transform import Rotation

    from pepnet.filter import smooth

    translation, quaternion = smooth(labels.t_end, pred[:, :3], euler_to_quaternion(pred[:, 3:]), **params)
    euler = np.unwrap(Rotation.from_quat(quaternion).as_euler("xyz"), axis=0)
    return np.concatenate([translation, euler], axis=1)


def _filtered(held: list[HeldOut], preds: list[np.ndarray], **params: float) -> dict:
    """Held-out medians and jitter of the predictions after the pose filter (params: PoseFilter's)."""
    per_path, jitters = {}, {}
    for h, p in zip(held, preds, strict=True):
        pred = smoothed(p, h.labels, **params)
        per_path[h.name] = errors_of(pred, h.labels).summary()
        jitters[h.name] = jitter(pred, h.labels)
    return {"params": params, "held_out": per_path, "mean": mean_of_medians(per_path), "jitter": jitters}


def score_filter(result: dict, run_dir: str | Path, **params: float) -> dict:
    """A finished run's held-out medians and jitter with the pose filter, from its kept predictions."""
    preds = np.load(Path(run_dir) / "held_out.npz")
    names = list(result["held_out"])
    held = held_out_windows([Path(result["held_out_paths"][n]) for n in names], 1024)
    return _filtered(held, [preds[h.name] for h in held], **params)


def train_config(root: str | Path, out: str | Path, scene: str, spec: RunSpec, threads: int | None = None):
    """The TrainConfig of one run: spec's model on the scene's first K paths, OUT/<scene>/<spec.name>/,
    resumed from its last.pt when there is one."""
    from pepnet.model.train import TrainConfig

    train_paths, _ = scene_paths(root, get_scene(scene), spec.paths)
    run_dir = Path(out) / scene / spec.name
    return TrainConfig(
        sequences=[str(p) for p in train_paths],
        out=str(run_dir),
        model=spec.model,
        split="random",
        test_fraction=0.1,  # the interpolation figure: windows between training windows of the same paths
        val_fraction=0.1,
        max_windows=spec.windows_per_path,
        epochs=spec.epochs,
        init_seed=spec.init_seed,
        jitter=spec.jitter,
        sampling=spec.sampling,
        threads=threads,
        resume=str(run_dir / "last.pt") if (run_dir / "last.pt").is_file() else None,
    )


def run(root: str | Path, out: str | Path, scene: str, spec: RunSpec, threads: int | None = None) -> dict:
    """Train spec's model on the scene's first K paths (resumable) and score it on the held-out paths:
    OUT/<scene>/<spec.name>/ holds the checkpoints, history.json and scene.json (the scores)."""
    from pepnet.model.evaluate import evaluate
    from pepnet.model.train import train

    run_dir = Path(out) / scene / spec.name
    result_path = run_dir / "scene.json"
    if result_path.is_file():
        return json.loads(result_path.read_text())
    cfg = train_config(root, out, scene, spec, threads)
    train(cfg)
    interpolation = evaluate(run_dir / "best.pt", run_dir / "interpolation", plots=False)["mean"]
    result = {"scene": scene, "run": spec.name, "spec": asdict(spec), "interpolation": interpolation}
    result |= score(root, run_dir / "best.pt", scene, keep=run_dir / "held_out.npz")
    write_bytes_atomic(result_path, json.dumps(result, indent=2).encode())
    return result


def score(root: str | Path, checkpoint: str | Path, scene: str, keep: str | Path | None = None) -> dict:
    """A checkpoint's held-out medians (per path and their mean) and jitter on a built scene's
    held-out paths, raw and with the pose filter at its defaults; keep: an .npz for the predictions."""
    from pepnet.model.checkpoint import load_checkpoint

    _, held_paths = scene_paths(root, get_scene(scene), 1)
    num_points = load_checkpoint(checkpoint).data_summary["num_points"]  # the windows it was trained on
    held = held_out_windows(held_paths, num_points)
    preds = predict_held_out(checkpoint, held)
    per_path = {h.name: errors_of(p, h.labels).summary() for h, p in zip(held, preds, strict=True)}
    if keep:
        np.savez_compressed(keep, allow_pickle=False, **{h.name: p for h, p in zip(held, preds, strict=True)})
    return {
        "held_out": per_path,
        "held_out_paths": {h.name: str(p) for h, p in zip(held, held_paths, strict=True)},
        "jitter": {h.name: jitter(p, h.labels) for h, p in zip(held, preds, strict=True)},
        "mean": mean_of_medians(per_path),
        "filtered": _filtered(held, preds),
    }


def references(root: str | Path, out: str | Path, scene: str, paths: int) -> dict:
    """The constant pose and the nearest training pose on the held-out windows, for K = paths; written
    to OUT/<scene>/<reference>-k<paths>/scene.json. The lookup searches every pose window (200 Hz)
    of the K training paths: the densest retrieval database those paths give."""
    from pepnet.model.data.ijrr import load_sequence
    from pepnet.model.train import targets

    scene_spec = get_scene(scene)
    train_paths, held_paths = scene_paths(root, scene_spec, paths)
    folders = {name: Path(out) / scene / f"{name}-k{paths}" for name in REFERENCES}
    if all((f / "scene.json").is_file() for f in folders.values()):
        return {name: json.loads((f / "scene.json").read_text()) for name, f in folders.items()}
    seen = []
    for path in train_paths:
        seq = load_sequence(path)
        labels = label_windows(seq, cut(seq, 1024, "pose"))
        seen.append((targets(labels)[labels.valid], labels.quaternion[labels.valid]))
    seen_targets = np.concatenate([t for t, _ in seen])
    seen_quaternions = np.concatenate([q for _, q in seen])
    held = held_out_windows(held_paths, 1024)
    results = {}
    for name in REFERENCES:
        per_path, nearest = {}, {}
        for h in held:
            if name == "constant":
                pred = np.repeat(seen_targets.mean(axis=0, keepdims=True), len(h.bounds), 0)
            else:
                arg, distance = pose_distance(
                    h.labels.translation, h.labels.quaternion, seen_targets[:, :3], seen_quaternions
                )
                pred = seen_targets[arg]
                nearest[h.name] = distance.tolist()
            per_path[h.name] = errors_of(pred, h.labels).summary()
        result = {"scene": scene, "run": f"{name}-k{paths}", "held_out": per_path}
        result["mean"] = mean_of_medians(per_path)
        if nearest:
            result["nearest_distance"] = nearest  # per held-out window: m + rad to the nearest training pose
        folder = folders[name]
        folder.mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(folder / "scene.json", json.dumps(result).encode())
        results[name] = result
    return results


def report(out: str | Path) -> dict[str, dict[str, dict]]:
    """Every finished run and reference under OUT: {scene: {run name: scene.json}}; a network's run
    also gets its scores with the pose filter at its defaults (computed once, kept in scene.json)."""
    table: dict[str, dict[str, dict]] = {}
    for path in sorted(Path(out).glob("*/*/scene.json")):
        result = json.loads(path.read_text())
        if "filtered" not in result and (path.parent / "held_out.npz").is_file():
            result["filtered"] = score_filter(result, path.parent)
            write_bytes_atomic(path, json.dumps(result, indent=2).encode())
        table.setdefault(result["scene"], {})[result["run"]] = result
    return table


def markdown(table: dict[str, dict[str, dict]]) -> str:
    """Per scene: each run's held-out medians (mean over the held-out paths) raw and with the pose
    filter, its interpolation medians (test windows of its own training paths) and its jitter (the
    median window-to-window change against the true motion's), raw and filtered."""

    def pair(medians: dict | None, digits: int = 3) -> str:
        if not medians:
            return ""
        return f"{medians['median_translation_m']:.{digits}f} / {medians['median_rotation_deg']:.2f}"

    def ratios(jitters: dict | None) -> str:
        if not jitters:
            return ""
        m = np.median([j["ratio_m"] for j in jitters.values()])
        d = np.median([j["ratio_deg"] for j in jitters.values()])
        return f"{m:.1f} / {d:.1f}"

    lines = []
    for scene, runs in sorted(table.items()):
        lines += [
            f"**{scene}** (held-out paths: {', '.join(next(iter(runs.values()))['held_out'])}; m / deg)",
            "",
            "| run | held-out | held-out, filtered | interpolation | jitter (x true) | jitter, filtered |",
            "| --- | ---: | ---: | ---: | ---: | ---: |",
        ]
        for name, r in sorted(runs.items(), key=lambda kv: kv[1]["mean"]["median_translation_m"]):
            filtered = r.get("filtered") or {}
            cells = [
                pair(r["mean"]),
                pair(filtered.get("mean")),
                pair(r.get("interpolation")),
                ratios(r.get("jitter")),
                ratios(filtered.get("jitter")),
            ]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def plot_curves(out: str | Path, plots: str | Path) -> list[Path]:
    """Per scene and K: the learning curves of every run trained on K paths (training loss and
    validation medians, the validation windows being a tenth of the training paths' windows)."""
    from pepnet.model.plots import learning_curves

    written = []
    for scene, runs in report(out).items():
        by_k: dict[int, dict[str, list[dict]]] = {}
        for name, r in runs.items():
            history = Path(out) / scene / name / "history.json"
            if "spec" in r and history.is_file():
                by_k.setdefault(r["spec"]["paths"], {})[name] = json.loads(history.read_text())
        for k, histories in sorted(by_k.items()):
            path = Path(plots) / f"curves_{scene}_k{k}.png"
            learning_curves(histories, path, title=f"{scene}: {k} training paths")
            written.append(path)
    return written


def plot_distance(out: str | Path, plots: str | Path) -> list[Path]:
    """Per scene with a nearest-pose reference: every run's held-out error against the distance to the
    nearest training pose (model/plots.py), for the runs trained on that reference's K paths."""
    from pepnet.model.plots import error_against_distance

    written = []
    for scene, runs in report(out).items():
        for ref in [r for name, r in runs.items() if name.startswith("nearest-pose-")]:
            k = int(ref["run"].rsplit("-k", 1)[1])
            names = list(ref["held_out"])
            distance = np.concatenate([ref["nearest_distance"][n] for n in names])
            errors = {}
            for name, r in runs.items():
                npz = Path(out) / scene / name / "held_out.npz"
                if r.get("spec", {}).get("paths") != k or not npz.is_file():
                    continue
                preds = np.load(npz)
                held = held_out_windows([Path(r["held_out_paths"][n]) for n in names], 1024)
                errors[name] = np.concatenate([score_errors(preds[h.name], h.labels) for h in held])
            path = Path(plots) / f"distance_{scene}_k{k}.png"
            error_against_distance(distance, errors, path, title=f"{scene}: held-out paths, K = {k}")
            written.append(path)
    return written


def score_errors(pred: np.ndarray, labels: WindowLabels) -> np.ndarray:
    """Per window: translation error (m) + rotation error (rad), the paper's Fig. 1 score."""
    e = errors_of(pred, labels)
    return e.translation_m + np.radians(e.rotation_deg)
