"""The simulated benchmark the bundled model is trained and scored on (docs/RESULTS.md).

No real sequence with ground truth can be downloaded here, so the benchmark
is simulated (docs/DESIGN.md, the simulator): both scenes ("shapes", "poster") under all
three IJRR motion kinds (rotation, translation, 6dof), each sequence from a
fixed seed, written in the IJRR layout by `pepnet simulate`'s simulator.
`pepnet benchmark build DIR` makes it; the same command always gives the
same events.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from pepnet.files import write_bytes_atomic

MANIFEST = "benchmark.json"


@dataclass(frozen=True)
class BenchmarkSequence:
    scene: str
    motion: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.scene}_{self.motion}"


# Seconds per sequence: at 200 Hz at least 2,000 pose windows each, as the paper's protocol wants.
DURATION_S = 11.0

SEQUENCES = tuple(
    BenchmarkSequence(scene, motion, seed=10 * i + j + 1)
    for i, scene in enumerate(("shapes", "poster"))
    for j, motion in enumerate(("rotation", "translation", "6dof"))
)


def build(out_dir: str | Path, duration_s: float = DURATION_S, only: list[str] | None = None) -> list[Path]:
    """Simulate the benchmark's sequences into out_dir/<scene>_<motion>/; returns their folders.

    A sequence whose folder exists with the same recipe in the manifest is kept, so an
    interrupted build resumes where it stopped.
    """
    from pepnet.model.simulator.simulate import simulate_sequence

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    manifest_path = out / MANIFEST
    done = json.loads(manifest_path.read_text())["sequences"] if manifest_path.is_file() else []
    known = {d["name"]: d for d in done}
    chosen = [s for s in SEQUENCES if only is None or s.name in only]
    if only and len(chosen) != len(only):
        raise ValueError(f"only: unknown sequence names; the benchmark has {[s.name for s in SEQUENCES]}")
    paths = []
    for s in chosen:
        recipe = {**asdict(s), "name": s.name, "duration_s": duration_s}
        folder = out / s.name
        if known.get(s.name, {}).get("recipe") == recipe and (folder / "events.txt").is_file():
            paths.append(folder)
            continue
        path = Path(simulate_sequence(folder, s.scene, s.motion, duration_s, s.seed))
        known[s.name] = {"name": s.name, "path": str(path.relative_to(out)), "recipe": recipe}
        write_bytes_atomic(manifest_path, json.dumps({"sequences": list(known.values())}, indent=2).encode())
        paths.append(path)
    return paths


def sequence_paths(benchmark_dir: str | Path) -> list[Path]:
    """The benchmark's sequence folders, in the fixed order of SEQUENCES."""
    root = Path(benchmark_dir)
    manifest_path = root / MANIFEST
    if not manifest_path.is_file():
        raise ValueError(f"benchmark: {root} has no {MANIFEST}; run `pepnet benchmark build {root}` first")
    known = {d["name"]: root / d["path"] for d in json.loads(manifest_path.read_text())["sequences"]}
    return [known[s.name] for s in SEQUENCES if s.name in known]


def bundle(checkpoint: str | Path, assets: str | Path) -> tuple[Path, Path]:
    """The shipped default model from a trained checkpoint: weights, label statistics and the data
    record without the optimiser state (pepnet-tiny.pt), and its ONNX export (pepnet-tiny.onnx)."""
    from pepnet.export import export_onnx
    from pepnet.model.checkpoint import load_checkpoint, save_checkpoint

    ckpt = load_checkpoint(checkpoint)
    ckpt.extra = {k: v for k, v in ckpt.extra.items() if k not in ("optimizer", "scheduler")}
    assets = Path(assets)
    pt, onnx_path = assets / f"{ckpt.config.name}.pt", assets / f"{ckpt.config.name}.onnx"
    save_checkpoint(pt, ckpt)
    export_onnx(ckpt, onnx_path)
    return pt, onnx_path
