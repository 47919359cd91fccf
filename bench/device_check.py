"""The GPU check and the converged comparison, in one command sized to a device lease (docs/GPU.md).

    python bench/device_check.py --budget-s 390                                  # a GPU machine: $OUT
    nice -n 10 .venv/bin/python bench/device_check.py --toy --out /tmp/rehearsal  # any CPU, minutes

In order, each phase timed and written to OUT/summary.json as soon as it ends (a run stopped at its
limit keeps what it finished, and a phase that fails is recorded without ending the run):
1. install: when `pepnet` is not importable, `pip install --no-deps -e .` against the torch that is
   there (a plain install into /tmp/pepnet-site where the environment is read-only); then a restart;
2. tests: tests/test_cuda.py in a pytest process (each skips without CUDA, saying why), while
3. data: the sequences are simulated, `--data scene` (default): the scene benchmark's paths
   (`pepnet benchmark scene build`: K training paths and the held-out ones), `--data protocol`:
   one sequence of `pepnet benchmark build` (shapes_6dof), windows at every pose, random split;
   placement: the nodes of the bundled graph that onnxruntime's CUDA provider leaves to the CPU, from
   its own partitioning log, where onnxruntime-gpu is installed (placement.log);
4. speed: training steps per variant on synthetic batches, on the GPU and on this machine's CPUs;
5. first epochs: one epoch of every variant, timed with its validation and checkpoint;
6. plan: epochs per variant from those times and what is left of the budget (`plan_epochs`:
   at least --min-epochs, 100, for PEPNet-tiny and the CNN where that leaves full PEPNet two);
7. train: every variant resumed from its first epoch onto its planned cosine (the first epoch of
   a cosine does not depend on its length, so this is the planned run), stopped before an epoch
   that would end past the budget (less the reserve for scoring);
8. score: the benchmark's own run function (`scene_benchmark.run`, `protocol.run`) finds the run
   trained and scores it exactly as `pepnet benchmark scene run` / `protocol` would;
9. report: report.md (speeds, the benchmark's table, ratios to the frame CNN with their spread over
   held-out paths and seeds), curves.png (learning curves), runs.tar (each run's best.pt without
   optimiser state, history.json, scores and trainer log).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import re
import shutil
import statistics
import subprocess
import sys
import tarfile
import time
import traceback
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import IO

ROOT = Path(__file__).resolve().parent.parent
VARIANTS = ("pepnet-tiny", "baseline", "pepnet")  # full PEPNet last: the slowest, stopped first if late
REFERENCE = "baseline"  # the frame CNN the ratios are taken to
RESTARTED = "PEPNET_DEVICE_CHECK_INSTALLED"
STARTED = "PEPNET_DEVICE_CHECK_STARTED"  # time.time() of the first start, kept across the restart
SITE = Path("/tmp/pepnet-site")


@dataclass(frozen=True)
class Scale:
    """What one size of the run trains on, and for how long at least and at most."""

    duration_s: float | None  # simulated seconds per sequence or path (None: the benchmark's own)
    paths: int  # the scene benchmark's K training paths
    path_windows: int  # and the windows kept per training path, evenly spaced
    sequence_windows: int | None  # the protocol's windows of its sequence (None: one per pose, all)
    batch_size: int
    min_epochs: int  # for PEPNet-tiny and the CNN, when the budget allows
    max_epochs: int
    gpu_steps: int  # synthetic steps timed per variant on the GPU
    cpu_steps: int  # and on the CPU
    reserve_s: float  # kept back from the budget for scoring and the report


# The benchmarks' own settings (batch 32, 400 windows a path, every pose of a sequence) with K = 4
# paths: 7 paths of 12 s are simulated while the tests run. The reserve is for scoring, which
# predicts the held-out paths on the CPU (scene_benchmark.predict_held_out).
DEVICE = Scale(None, 4, 400, None, 32, 100, 1000, 20, 2, 120.0)
TOY = Scale(1.0, 1, 48, 48, 8, 2, 2, 1, 1, 10.0)  # the CPU rehearsal


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=os.environ.get("OUT"), help="results (default: $OUT)")
    p.add_argument("--budget-s", type=float, default=390.0, help="seconds the whole script may take")
    p.add_argument("--toy", action="store_true", help="rehearsal size: 1 s of data, 48 windows, 2 epochs")
    p.add_argument(
        "--data",
        choices=("scene", "protocol"),
        default="scene",
        help="scene: train on K paths, score on held-out paths; protocol: one sequence, random split",
    )
    p.add_argument("--scene", default="shapes", help="--data scene: shapes or poster")
    p.add_argument("--paths", type=int, help="--data scene: K training paths (default 4, toy 1)")
    p.add_argument("--sequence", default="shapes_6dof", help="--data protocol: the benchmark sequence")
    p.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated models to train")
    p.add_argument("--seeds", type=int, default=1, help="initial seeds per variant (more: the spread)")
    p.add_argument("--min-epochs", type=int, help="epochs PEPNet-tiny and the CNN get first (default 100)")
    p.add_argument("--max-epochs", type=int, help="most epochs of any run (default 1000, the paper's)")
    p.add_argument("--device", choices=("auto", "cuda", "cpu"), default="auto")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument(
        "--work",
        type=Path,
        default=ROOT / "runs" / "device",
        help="data and runs (ignored by git: kept between calls)",
    )
    p.add_argument("--skip-tests", action="store_true", help="train only (a rerun after the tests passed)")
    args = p.parse_args(argv)
    if args.out is None:
        p.error("--out: give a folder, or set OUT")
    if args.seeds < 1:
        p.error(f"--seeds: must be at least 1, got {args.seeds}")
    return args


# ---------------------------------------------------------------- planning (pure; tests/test_device_check.py


def plan_epochs(
    epoch_s: dict[str, float],
    budget_s: float,
    runs_per_variant: int = 1,
    floor: int = 100,
    floored: tuple[str, ...] = ("pepnet-tiny", "baseline"),
    cap: int = 1000,
) -> dict[str, int]:
    """Total epochs per variant, the first of each already trained, for budget_s seconds of the rest.

    All variants get the same number of epochs (the protocol's equal budget) when that is at least
    `floor`; otherwise the floored variants get `floor` if that leaves the others two epochs or
    more, and the others share what is left at equal epochs. Never more than `cap`, never below 1.
    """
    if any(s <= 0 for s in epoch_s.values()):
        raise ValueError(f"epoch_s: every epoch takes some time, got {epoch_s}")
    per_epoch = {v: s * runs_per_variant for v, s in epoch_s.items()}  # seconds per epoch of all seeds

    def common(variants: list[str], seconds: float) -> int:
        total = sum(per_epoch[v] for v in variants)
        return min(cap, 1 + max(0, math.floor(seconds / total)))

    everyone = common(list(epoch_s), budget_s)
    low = [v for v in epoch_s if v in floored]
    rest = [v for v in epoch_s if v not in floored]
    if everyone >= floor or not low:
        return dict.fromkeys(epoch_s, everyone)
    lifted = min(floor, cap)
    left = budget_s - sum((lifted - 1) * per_epoch[v] for v in low)
    if left <= 0 or (rest and common(rest, left) < 2):  # the floor does not fit: equal epochs for all
        return dict.fromkeys(epoch_s, everyone)
    return {v: lifted if v in floored else common(rest, left) for v in epoch_s}


def test_counts(text: str) -> dict[str, int]:
    """pytest's last line as counts: {'passed': 6, 'skipped': 2}."""
    last = text.strip().splitlines()[-1] if text.strip() else ""
    counts = {}
    for part in last.strip("= ").split(" in ")[0].split(", "):
        number, _, word = part.partition(" ")
        if number.isdigit():
            counts[word] = int(number)
    return counts


def ratios(scores: dict[tuple[str, int], dict], models: list[str], reference: str = REFERENCE) -> dict:
    """Each model's medians over the reference's, for every part (held-out path or sequence) of every
    seed: the median ratio and its range, translation and rotation."""
    out: dict = {}
    for model in models:
        tx, rx = [], []
        for (name, seed), score in scores.items():
            ref = scores.get((reference, seed))
            if name != model or ref is None:
                continue
            for part, medians in score["parts"].items():
                base = ref["parts"][part]
                if base["median_translation_m"] > 0:
                    tx.append(medians["median_translation_m"] / base["median_translation_m"])
                if base["median_rotation_deg"] > 0:
                    rx.append(medians["median_rotation_deg"] / base["median_rotation_deg"])
        if tx or rx:
            out[model] = {
                key: {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}
                for key, xs in (("tx", tx), ("rx", rx))
                if xs
            }
    return out


# ---------------------------------------------------------------- the record of the run


class Record:
    """summary.json and device_check.log in OUT, written as the phases end."""

    def __init__(self, out: Path, args: argparse.Namespace):
        self.out = out
        out.mkdir(parents=True, exist_ok=True)
        self.log_file = (out / "device_check.log").open("a")
        self.data: dict = {"args": {k: str(v) for k, v in vars(args).items()}, "phases": {}}

    def log(self, text: str) -> None:
        line = f"[{time.strftime('%H:%M:%S')}] {text}"
        print(line, flush=True)
        self.log_file.write(line + "\n")
        self.log_file.flush()

    def save(self) -> None:
        tmp = self.out / "summary.json.tmp"
        tmp.write_text(json.dumps(self.data, indent=2, default=str))
        tmp.replace(self.out / "summary.json")

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[dict]:
        """Time a phase; an exception is recorded (its traceback in the log) and does not end the run."""
        entry: dict = {}
        self.log(f"{name}: start")
        t0 = time.perf_counter()
        try:
            yield entry
            entry["ok"] = True
        except Exception as err:
            entry.update(ok=False, error=f"{type(err).__name__}: {err}")
            self.log(f"{name}: FAILED {entry['error']}\n{traceback.format_exc()}")
        entry["seconds"] = round(time.perf_counter() - t0, 2)
        self.data["phases"][name] = entry
        self.log(f"{name}: {'done' if entry['ok'] else 'failed'} in {entry['seconds']} s")
        self.save()


# ---------------------------------------------------------------- 1. install


def install() -> None:
    """Make `pepnet` importable against the torch that is there, then restart this script."""
    try:
        import pepnet.model.train  # noqa: F401

        return
    except ImportError:
        if os.environ.get(RESTARTED):
            raise
    print(f"install: pepnet is not importable; pip install --no-deps -e {ROOT}", flush=True)
    pip = [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--no-build-isolation"]
    env = dict(os.environ)
    if subprocess.run([*pip, "-e", str(ROOT)]).returncode != 0:  # a read-only environment
        subprocess.run([*pip, "--target", str(SITE), str(ROOT)], check=True)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(SITE), env.get("PYTHONPATH")]))
    os.execve(sys.executable, [sys.executable, *sys.argv], {**env, RESTARTED: "1"})


def environment() -> dict:
    import torch

    cuda = torch.cuda.is_available()
    return {
        "python": sys.version.split()[0],
        "torch": torch.__version__,
        "cuda": torch.version.cuda if cuda else None,
        "gpu": torch.cuda.get_device_name(0) if cuda else None,
        "gpus": torch.cuda.device_count(),
        "cpus": os.cpu_count(),
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip(),
    }


def start_tests(out: Path) -> tuple[subprocess.Popen, IO[str]]:
    log = (out / "tests.log").open("w")
    cmd = [sys.executable, "-m", "pytest", "tests/test_cuda.py", "-q", "-rA", "-p", "no:cacheprovider"]
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT), log


def placement(model: Path, log_path: Path) -> dict:
    """Which nodes of an exported graph onnxruntime's CUDA provider leaves to the CPU: the counts of its
    own partitioning log ("Node(s) placed on [provider]. Number of nodes: n", at verbose level) and
    those lines with the nodes they list in log_path. Nothing where this onnxruntime has no CUDA
    provider (the onnxruntime-gpu package is not installed)."""
    import onnxruntime as ort

    if "CUDAExecutionProvider" not in ort.get_available_providers():
        return {"cuda_provider": False, "available": ort.get_available_providers()}
    code = (
        "import sys, onnxruntime as ort; ort.set_default_logger_severity(0); "
        "ort.InferenceSession(sys.argv[1], providers=['CUDAExecutionProvider', 'CPUExecutionProvider'])"
    )
    run = subprocess.run(
        [sys.executable, "-c", code, str(model)], capture_output=True, text=True, timeout=300
    )
    kept, inside = [], False
    for line in (run.stdout + run.stderr).splitlines():
        inside = "placed on [" in line or (inside and line[:1].isspace())
        if inside:
            kept.append(line)
    log_path.write_text("\n".join(kept) + "\n")
    found = re.findall(r"placed on \[(\w+)\]\. Number of nodes: (\d+)", "\n".join(kept))
    return {"cuda_provider": True, "returncode": run.returncode, "nodes": {p: int(n) for p, n in found}}


# ---------------------------------------------------------------- the two benchmarks


class SceneData:
    """The scene benchmark (model/scene_benchmark.py): K training paths through a scene, scored on
    held-out paths; runs under WORK/runs/<scene>/<run name>/ as `pepnet benchmark scene run` names them."""

    def __init__(self, args: argparse.Namespace, scale: Scale):
        self.root, self.runs, self.scene = args.work / "scenes", args.work / "runs", args.scene
        self.paths, self.max_windows, self.duration_s = (
            args.paths or scale.paths,
            scale.path_windows,
            scale.duration_s,
        )

    def build(self) -> None:
        from pepnet.model import scene_benchmark as sb

        sb.build(self.root, [self.scene], self.paths, self.duration_s or sb.PATH_DURATION_S)

    def spec(self, model: str, seed: int, epochs: int):
        from pepnet.model import scene_benchmark as sb

        return sb.RunSpec(model, self.paths, self.max_windows, epochs, seed)

    def run_dir(self, model: str, seed: int, epochs: int) -> Path:
        return self.runs / self.scene / self.spec(model, seed, epochs).name

    def config(self, model: str, seed: int, epochs: int):
        """The TrainConfig that scene_benchmark.run trains for this run."""
        from pepnet.model import scene_benchmark as sb

        return sb.train_config(self.root, self.runs, self.scene, self.spec(model, seed, epochs))

    def score(self, model: str, seed: int, epochs: int) -> dict:
        from pepnet.model import scene_benchmark as sb

        result = sb.run(self.root, self.runs, self.scene, self.spec(model, seed, epochs))
        return {"mean": result["mean"], "parts": result["held_out"], "interpolation": result["interpolation"]}

    def table(self) -> str:
        from pepnet.model import scene_benchmark as sb

        sb.references(self.root, self.runs, self.scene, self.paths)
        return sb.markdown(sb.report(self.runs))


class ProtocolData:
    """The paper's protocol (model/protocol.py) on one sequence of the simulated benchmark: windows at
    every pose, random 70/30 split; runs under WORK/runs/seed<n>/random/<model>/<sequence>/."""

    def __init__(self, args: argparse.Namespace, scale: Scale):
        self.root, self.runs, self.sequence = args.work / "benchmark", args.work / "runs", args.sequence
        self.max_windows, self.duration_s = scale.sequence_windows, scale.duration_s

    def build(self) -> None:
        from pepnet.model import benchmark

        benchmark.build(self.root, self.duration_s or benchmark.DURATION_S, [self.sequence])

    def run_dir(self, model: str, seed: int, epochs: int) -> Path:
        return self.runs / f"seed{seed}" / "random" / model / self.sequence

    def options(self, seed: int) -> dict:
        return {"max_windows": self.max_windows, "init_seed": seed or None}  # seed 0: the protocol's run

    def config(self, model: str, seed: int, epochs: int):
        """The TrainConfig that protocol.run trains for this run."""
        from pepnet.model.train import TrainConfig

        return TrainConfig(
            sequences=[str(self.root / self.sequence)],
            out=str(self.run_dir(model, seed, epochs)),
            model=model,
            split="random",
            epochs=epochs,
            **self.options(seed),
        )

    def score(self, model: str, seed: int, epochs: int) -> dict:
        from pepnet.model import protocol

        out = self.runs / f"seed{seed}"
        result = protocol.run(
            self.root, out, [model], "random", epochs, [self.sequence], **self.options(seed)
        )
        medians = result[model]["sequences"][self.sequence]
        return {"mean": medians, "parts": {self.sequence: medians}}

    def table(self) -> str:
        from pepnet.model import protocol

        result = protocol.report(self.runs / "seed0" / "random")
        order = [*(m for m in VARIANTS if m in result), *protocol.REFERENCES]
        return protocol.markdown(result, REFERENCE if REFERENCE in result else order[0], order)


# ---------------------------------------------------------------- 4. speed


def step_speed(model: str, device: str, batch: int, steps: int) -> float:
    """Windows per second of training steps (forward, backward, Adam) on a synthetic batch: cached
    sampling indices for PEPNet, event-count images for the CNN; median over steps after one warm-up."""
    import numpy as np
    import torch

    from pepnet.model import networks
    from pepnet.model.loss import PoseLoss

    torch.manual_seed(0)
    net = networks.create(model, (240, 180), 1024).to(device)
    opt = torch.optim.Adam(net.parameters(), 1e-3, weight_decay=1e-4, fused=True)
    rng = np.random.default_rng(0)
    if networks.input_key(net) == "frames":
        x = torch.from_numpy(rng.poisson(0.05, (batch, 2, *net.config.image_size)).astype(np.float32))
        extra: list = []
    else:
        points = rng.random((batch, 1024, 3), dtype=np.float32)
        points[..., 2].sort(axis=1)  # time-ordered, as windows are
        x = torch.from_numpy(points)
        with torch.no_grad():
            extra = [net.sample(x.to(device))]
    x, target, loss_fn = x.to(device), torch.randn(batch, 6, device=device), PoseLoss()
    times = []
    for _ in range(steps + 1):
        if device == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss = loss_fn(net(x, *extra), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if device == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return batch / statistics.median(times[1:])


# ---------------------------------------------------------------- 5.-7. training


def train_epochs(cfg, device: str, deadline: float, log_path: Path) -> dict:
    """Train cfg's remaining epochs (a fresh run, or cfg.resume's) in this process, stopping before an
    epoch that would end past the deadline (by the last epoch's time); the trainer's lines and bars
    go to log_path."""
    import torch

    from pepnet.model.train import Processes, end_epoch, fit_epoch, set_up

    with log_path.open("a") as log, contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        t0 = time.perf_counter()
        run = set_up(replace(cfg, device=device), Processes(device=torch.device(device)))
        setup_s, epochs = time.perf_counter() - t0, []
        for epoch in range(run.start, cfg.epochs + 1):
            if time.time() + (epochs[-1] if epochs else 0.0) > deadline:
                print(f"deadline: stopped before epoch {epoch} of {cfg.epochs}", flush=True)
                break
            t1 = time.perf_counter()
            end_epoch(run, fit_epoch(run, epoch))
            epochs.append(time.perf_counter() - t1)
    return {"setup_s": round(setup_s, 2), "epoch_s": [round(s, 3) for s in epochs], "history": run.history}


def run_name(model: str, seed: int) -> str:
    return model if seed == 0 else f"{model}-seed{seed}"


# ---------------------------------------------------------------- 9. the report


def markdown(data: dict, table: str) -> str:
    env, lines = data.get("env", {}), ["# Device check", ""]
    phases = ", ".join(f"{k} {v['seconds']}{'' if v['ok'] else ' FAILED'}" for k, v in data["phases"].items())
    lines += [
        f"{env.get('gpu') or 'no GPU'}, torch {env.get('torch')}, CUDA {env.get('cuda')}, "
        f"{env.get('cpus')} CPUs, commit {env.get('commit')}; data {data['args']['data']}",
        "",
        f"phases (s): {phases}",
        "",
        f"tests/test_cuda.py: {data.get('tests', 'not run')}",
        "",
        f"onnxruntime's CUDA provider on the bundled graph: {data.get('placement', 'not run')}",
        "",
    ]
    speed, trainer = data.get("speed", {}), data.get("trainer_windows_per_s", {})
    if speed:
        lines += [
            "| variant | GPU step windows/s | CPU step windows/s | GPU / CPU | trainer windows/s (median) |",
            "| --- | ---: | ---: | ---: | ---: |",
        ]
        for model, s in speed.items():
            gpu, cpu, t = s.get("gpu"), s.get("cpu"), trainer.get(model)
            cells = [f"{v:.1f}" if v else "" for v in (gpu, cpu)]
            cells += [f"{gpu / cpu:.1f}x" if gpu and cpu else "", f"{t:.1f}" if t else ""]
            lines.append(f"| {model} | " + " | ".join(cells) + " |")
        lines.append("")
    runs = data.get("runs", {})
    if runs:
        lines += ["| run | epochs done (planned) | first epoch s | train s |", "| --- | ---: | ---: | ---: |"]
        for name, r in runs.items():
            lines.append(
                f"| {name} | {r.get('epochs_done', 1)} ({r.get('epochs_planned', '')}) | "
                f"{r.get('first_epoch_s', '')} | {r.get('train_s', '')} |"
            )
        lines.append("")
    if table:
        lines += [table, ""]
    for model, r in data.get("ratios", {}).items():
        cells = [
            f"{key.upper()} {v['median']:.2f}x ({v['min']:.2f}-{v['max']:.2f} over {v['n']})"
            for key, v in r.items()
        ]
        lines.append(f"- {model} / {REFERENCE}: " + ", ".join(cells))
    return "\n".join(lines) + "\n"


def pack_runs(run_dirs: dict[str, Path], logs: Path, tar_path: Path) -> None:
    """Each run's best.pt without optimiser and scheduler state, its JSON records and trainer log."""
    from pepnet.model.checkpoint import load_checkpoint, save_checkpoint

    with tarfile.open(tar_path, "w") as tar:
        for name, folder in run_dirs.items():
            if (folder / "best.pt").is_file():
                ckpt = load_checkpoint(folder / "best.pt")
                ckpt.extra = {k: v for k, v in ckpt.extra.items() if k not in ("optimizer", "scheduler")}
                save_checkpoint(folder / "best-slim.pt", ckpt)
                tar.add(folder / "best-slim.pt", arcname=f"{name}/best.pt")
            for record in sorted(folder.glob("*.json")):
                tar.add(record, arcname=f"{name}/{record.name}")
            if (logs / f"{name}.log").is_file():
                tar.add(logs / f"{name}.log", arcname=f"{name}/train.log")


# ---------------------------------------------------------------- the run


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    start = float(os.environ.setdefault(STARTED, str(time.time())))
    deadline = start + args.budget_s
    install()  # restarts the script when it had to install
    import torch

    scale = TOY if args.toy else DEVICE
    scale = replace(
        scale, min_epochs=args.min_epochs or scale.min_epochs, max_epochs=args.max_epochs or scale.max_epochs
    )
    if args.device == "auto":
        args.device = "cuda" if torch.cuda.is_available() else "cpu"
    models = [m for m in args.variants.split(",") if m]
    data = (SceneData if args.data == "scene" else ProtocolData)(args, scale)
    rec = Record(args.out, args)
    rec.data["scale"] = asdict(scale)
    logs = args.work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    with rec.phase("environment"):
        rec.data["env"] = environment()
        rec.log(json.dumps(rec.data["env"]))

    tests = None if args.skip_tests else start_tests(args.out)
    quiet = (logs / "data.log").open("w")  # the simulator's progress bars
    with rec.phase("data") as built, contextlib.redirect_stdout(quiet), contextlib.redirect_stderr(quiet):
        data.build()
    quiet.close()
    if tests:
        with rec.phase("tests") as entry:
            process, log = tests
            try:  # a hung test must not take the lease: at most half of what is left
                entry["returncode"] = process.wait(timeout=max(30.0, (deadline - time.time()) / 2))
            except subprocess.TimeoutExpired:
                process.kill()
                entry["returncode"] = process.wait()
            log.close()
            rec.data["tests"] = test_counts((args.out / "tests.log").read_text())
            rec.log(f"tests: {rec.data['tests']}")
            if entry["returncode"] not in (0, 5):  # 5: no test ran (collected none)
                raise RuntimeError(f"pytest exited with {entry['returncode']} (tests.log)")

    with rec.phase("placement"):
        from pepnet import BUNDLED_MODEL

        rec.data["placement"] = placement(BUNDLED_MODEL, args.out / "placement.log")
        rec.log(f"placement: {rec.data['placement']}")

    with rec.phase("speed"):
        speed = rec.data["speed"] = {}
        for model in models:
            s = speed[model] = {}
            if args.device == "cuda":
                s["gpu"] = step_speed(model, "cuda", scale.batch_size, scale.gpu_steps)
            s["cpu"] = step_speed(model, "cpu", scale.batch_size, scale.cpu_steps)
            rec.log(f"speed {model}: {s}")
    if not built["ok"]:
        return 1

    runs: dict = rec.data.setdefault("runs", {})
    with rec.phase("first epochs"):
        for model in models:
            for seed in range(args.seeds):
                cfg = replace(
                    data.config(model, seed, 1),
                    batch_size=scale.batch_size,
                    num_workers=args.workers,
                    resume=None,  # a fresh run (below)
                )
                shutil.rmtree(cfg.out, ignore_errors=True)  # a fresh run: nothing of an earlier call's
                done = train_epochs(cfg, args.device, math.inf, logs / f"{run_name(model, seed)}.log")
                runs[run_name(model, seed)] = {
                    "setup_s": done["setup_s"],
                    "first_epoch_s": done["epoch_s"][0],
                }
                rec.log(f"first epoch {run_name(model, seed)}: {runs[run_name(model, seed)]}")

    with rec.phase("plan") as entry:
        left = deadline - time.time() - scale.reserve_s
        setups = sum(r["setup_s"] for r in runs.values())  # paid again by each resumed run
        seconds = {
            m: statistics.mean(runs[run_name(m, s)]["first_epoch_s"] for s in range(args.seeds))
            for m in models
        }
        plan = plan_epochs(seconds, left - setups, args.seeds, scale.min_epochs, cap=scale.max_epochs)
        entry.update(budget_left_s=round(left, 1), epochs=plan)
        rec.log(f"plan: {plan} in {left:.0f} s")

    run_dirs: dict[str, Path] = {}
    with rec.phase("train"):
        for model in models:
            for seed in range(args.seeds):
                name = run_name(model, seed)
                first, cfg = data.config(model, seed, 1), data.config(model, seed, plan[model])
                if first.out != cfg.out:  # the scene benchmark names a run by its epochs
                    shutil.rmtree(cfg.out, ignore_errors=True)
                    shutil.copytree(first.out, cfg.out)
                cfg = replace(cfg, batch_size=scale.batch_size, num_workers=args.workers)
                cfg.resume = str(Path(cfg.out) / "last.pt")
                t0 = time.perf_counter()
                done = train_epochs(cfg, args.device, deadline - scale.reserve_s, logs / f"{name}.log")
                epochs = done["history"][-1]["epoch"]
                run_dirs[name] = data.run_dir(model, seed, epochs)
                if run_dirs[name] != Path(cfg.out):  # stopped early, and the benchmark names runs by epochs
                    shutil.rmtree(
                        run_dirs[name], ignore_errors=True
                    )  # the first epoch's, if it stopped there
                    Path(cfg.out).rename(run_dirs[name])
                runs[name].update(
                    epochs_planned=plan[model],
                    epochs_done=epochs,
                    train_s=round(time.perf_counter() - t0, 1),
                    history=done["history"],
                )
                rec.log(f"trained {name}: {epochs} of {plan[model]} epochs")
                rec.save()
        rec.data["trainer_windows_per_s"] = {
            m: statistics.median(h["windows_per_s"] for h in runs[m]["history"]) for m in models
        }

    scores: dict[tuple[str, int], dict] = {}
    with rec.phase("score"):
        for model in models:
            for seed in range(args.seeds):
                name = run_name(model, seed)
                if "epochs_done" in runs.get(name, {}):
                    with (logs / f"{name}.log").open("a") as log, contextlib.redirect_stdout(log):
                        scores[model, seed] = data.score(model, seed, runs[name]["epochs_done"])
                    runs[name]["score"] = scores[model, seed]
                    rec.log(f"scored {name}: {scores[model, seed]['mean']}")
        rec.data["ratios"] = ratios(scores, [m for m in models if m != REFERENCE])

    table = ""
    with rec.phase("report"):
        from pepnet.model.plots import learning_curves

        table = data.table()
        histories = {name: r["history"] for name, r in runs.items() if r.get("history")}
        where = args.scene if args.data == "scene" else args.sequence
        title = f"{args.data} ({where}), {rec.data['env'].get('gpu') or args.device}"
        learning_curves(histories, args.out / "curves.png", title=title)
        pack_runs(run_dirs, logs, args.out / "runs.tar")
    (args.out / "report.md").write_text(markdown(rec.data, table))
    rec.log(f"finished in {time.time() - start:.0f} s of {args.budget_s:.0f}")
    return 0 if all(p["ok"] for p in rec.data["phases"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
