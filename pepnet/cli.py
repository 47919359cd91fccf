"""The `pepnet` command line. Each command imports its heavy dependencies lazily,
so that `pepnet serve` starts without torch and `pepnet --help` is instant."""

from __future__ import annotations

import json
from typing import Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.table import Table

from pepnet.model.train_config import TrainConfig  # torch-free: the train command's options
from pepnet.options import key_value, settings_options

app = typer.Typer(help="PEPNet event-camera pose relocalisation: train, export, serve.", no_args_is_help=True)
console = Console()


@app.callback()
def main() -> None:
    """PEPNet event-camera pose relocalisation: train, export, serve."""


@app.command()
def info(
    variant: Annotated[str, typer.Option(help="Named configuration: pepnet or pepnet-tiny.")] = "pepnet",
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of a table.")] = False,
) -> None:
    """Parameter count, multiply-accumulates per window and configuration of a variant."""
    from pepnet.model.config import get_config
    from pepnet.model.info import describe

    try:
        config = get_config(variant)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--variant") from None
    d = describe(config)
    if as_json:
        print(json.dumps(d))
        return
    table = Table(title=f"{variant}", show_header=False)
    table.add_row("parameters", f"{d['parameters']:,}")
    table.add_row("MACs per window", f"{d['macs'] / 1e9:.4f} G")
    for key, value in d["config"].items():
        table.add_row(key, str(value))
    console.print(table)


@app.command()
@settings_options(TrainConfig, positional=("sequences",))
def train(
    config: Annotated[
        str | None, typer.Option(help="TOML file of these settings (the same names); flags override it.")
    ] = None,
    **given: Any,
) -> None:
    """Train PEPNet or the frame baseline; run under `torchrun` for several processes (DDP)."""
    from pepnet.model.train import resume_config
    from pepnet.model.train import train as run

    try:
        if config:
            cfg = TrainConfig.from_toml(config, **given)
        elif "resume" in given:
            cfg = resume_config(given["resume"], **given)
        else:
            cfg = TrainConfig(**given)
        run(cfg)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    console.print(f"checkpoints: {cfg.out}/best.pt (best on validation), {cfg.out}/last.pt")


@app.command()
def evaluate(
    checkpoint: Annotated[str, typer.Argument(help="A checkpoint written by `pepnet train`.")],
    sequences: Annotated[
        list[str] | None, typer.Argument(help="Sequence paths replacing the recorded ones (same order).")
    ] = None,
    out: Annotated[
        str, typer.Option(help="Folder for metrics.json, metrics.md and the PNG plots.")
    ] = "runs/eval",
    plots: Annotated[bool, typer.Option(help="Write the PNG plots.")] = True,
    batch_size: Annotated[int, typer.Option()] = 64,
) -> None:
    """Median translation and rotation errors per sequence on the checkpoint's test windows."""
    from pepnet.model.evaluate import evaluate as run

    try:
        report = run(checkpoint, out, sequences or None, batch_size=batch_size, plots=plots)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    from pepnet.model.evaluate import markdown_table

    typer.echo(markdown_table(report))  # plain text: a Markdown table must not be wrapped


@app.command()
def simulate(
    out: Annotated[str, typer.Option(help="Sequence folder to write (IJRR layout).")],
    scene: Annotated[str, typer.Option(help="shapes or poster.")] = "shapes",
    motion: Annotated[str, typer.Option(help="rotation, translation, 6dof, survey or static.")] = "6dof",
    duration: Annotated[float, typer.Option(help="Seconds of simulated time.")] = 10.0,
    seed: Annotated[int, typer.Option(help="Shorthand: seeds the texture, the motion and the noise.")] = 0,
    scene_seed: Annotated[int | None, typer.Option(help="Seeds the texture alone (default: --seed).")] = None,
    motion_seed: Annotated[
        int | None, typer.Option(help="Seeds the trajectory alone (default: --seed).")
    ] = None,
    noise_seed: Annotated[
        int | None, typer.Option(help="Seeds the event noise alone (default: --seed).")
    ] = None,
    c_on: Annotated[float, typer.Option(help="Positive contrast threshold (log intensity).")] = 0.25,
    c_off: Annotated[float, typer.Option(help="Negative contrast threshold.")] = 0.25,
    sigma: Annotated[float, typer.Option(help="Per-pixel threshold mismatch (std).")] = 0.03,
    refractory_us: Annotated[float, typer.Option(help="Refractory period per pixel (us).")] = 100.0,
    noise_hz: Annotated[float, typer.Option(help="Background-activity events per pixel per second.")] = 0.1,
    depth: Annotated[float, typer.Option(help="Distance to the textured plane (m).")] = 1.2,
    speedup: Annotated[float, typer.Option(help="Speed at the end relative to the start.")] = 3.0,
    max_step_px: Annotated[float, typer.Option(help="Largest image motion between samples (px).")] = 1.0,
    distortion: Annotated[bool, typer.Option(help="Apply the DAVIS 240C's lens distortion.")] = True,
    progress: Annotated[bool, typer.Option(help="Show a progress bar.")] = True,
) -> None:
    """Simulate an event-camera sequence with exact ground truth (ESIM-style; docs/DESIGN.md, simulator)."""
    from pepnet.model.simulator import EventModel, simulate_sequence

    try:
        model = EventModel(
            c_on=c_on, c_off=c_off, sigma=sigma, refractory_us=refractory_us, noise_hz=noise_hz
        )
        options: dict[str, float | int | None] = {"depth": depth, "speedup": speedup}
        options |= {"max_step_px": max_step_px, "distortion": distortion}
        options |= {"scene_seed": scene_seed, "motion_seed": motion_seed, "noise_seed": noise_seed}
        path = simulate_sequence(
            out, scene, motion, duration, seed, progress=progress, events=model, **options
        )
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    recipe = json.loads((path / "simulation.json").read_text())
    console.print(
        f"{path}: {recipe['events']:,} events, {recipe['samples']:,} rendered samples, "
        f"{recipe['wall_seconds']} s ({duration / recipe['wall_seconds']:.2f}x real time)"
    )


@app.command()
def demo(
    out: Annotated[
        str, typer.Option(help="Folder for trajectory.png, poses.txt, poses-filtered.txt and demo.json.")
    ] = "demo",
    windows: Annotated[int, typer.Option(help="Windows to stream (from the path's start).")] = 400,
    model: Annotated[str | None, typer.Option(help="A model file (default: the bundled one).")] = None,
) -> None:
    """Serve the bundled model, stream a path through its scene that it never saw through the Python
    SDK over gRPC, print the raw and filtered median errors and poses/s, and plot them (pepnet/demo.py)."""
    from pathlib import Path

    from pepnet.demo import MODEL, run

    try:
        run(Path(out), windows=windows, model=Path(model) if model else MODEL)
    except (ValueError, RuntimeError) as err:
        raise typer.BadParameter(str(err)) from None


benchmark_app = typer.Typer(help="The simulated benchmark of docs/RESULTS.md.", no_args_is_help=True)
app.add_typer(benchmark_app, name="benchmark")


@benchmark_app.command("build")
def benchmark_build(
    out: Annotated[
        str, typer.Argument(help="Folder for the sequences and benchmark.json.")
    ] = "data/benchmark",
    duration: Annotated[float | None, typer.Option(help="Seconds per sequence (default 11).")] = None,
) -> None:
    """Simulate the benchmark's sequences (both scenes, all motion kinds, fixed seeds)."""
    from pepnet.model.benchmark import DURATION_S, build

    for path in build(out, DURATION_S if duration is None else duration):
        console.print(str(path))


@benchmark_app.command("bundle")
def benchmark_bundle(
    checkpoint: Annotated[str, typer.Argument(help="The trained checkpoint to ship (a best.pt).")],
    assets: Annotated[str, typer.Option(help="Where the bundled model goes.")] = "pepnet/assets",
) -> None:
    """Write the bundled default model: the checkpoint without optimiser state, and its ONNX export."""
    from pepnet.model.benchmark import bundle

    for path in bundle(checkpoint, assets):
        console.print(f"{path} ({path.stat().st_size / 1e6:.2f} MB)")


@benchmark_app.command("protocol")
def benchmark_protocol(
    benchmark: Annotated[str, typer.Argument(help="The folder `pepnet benchmark build` wrote.")],
    models: Annotated[list[str], typer.Option("--model", help="A model to compare; repeat the flag.")],
    out: Annotated[str, typer.Option(help="Run folder: <split>/<model>/<sequence>/.")] = "runs/protocol",
    split: Annotated[str, typer.Option(help="random or novel.")] = "random",
    epochs: Annotated[int, typer.Option()] = 20,
    only: Annotated[list[str] | None, typer.Option(help="Only these sequences; repeat the flag.")] = None,
    reference: Annotated[str, typer.Option(help="The model the ratios are taken to.")] = "baseline",
    threads: Annotated[int | None, typer.Option(help="Torch threads.")] = None,
    amp: Annotated[bool, typer.Option("--amp/--no-amp", help="bf16 autocast.")] = False,
    loss: Annotated[str, typer.Option(help="norm (the paper's) or mse (the authors' code).")] = "norm",
    sampling: Annotated[str, typer.Option(help="fixed (indices cached) or random (N of N + 1).")] = "fixed",
    arch: Annotated[
        list[str] | None, typer.Option(help="KEY=VALUE change to the network's config (ablation); repeat.")
    ] = None,
    windows: Annotated[
        str, typer.Option(help="pose (one per ground-truth pose) or stream (consecutive; ablation).")
    ] = "pose",
    init_seed: Annotated[
        int | None,
        typer.Option(help="Seed of the weights and batches alone (same split): run-to-run spread."),
    ] = None,
    jitter: Annotated[
        float,
        typer.Option(help="Std of noise on the training points' normalised coordinates (augmentation)."),
    ] = 0.0,
    report_only: Annotated[bool, typer.Option(help="Only print the table of what is finished.")] = False,
    plots: Annotated[str | None, typer.Option(help="Write learning curves per sequence here.")] = None,
) -> None:
    """The paper's protocol: one network per sequence and model, windows at every pose, references."""
    from pathlib import Path

    from pepnet.model import protocol

    try:
        if report_only:
            result = protocol.report(Path(out) / split)
        else:
            changes = dict(key_value(a, "arch") for a in arch or [])
            options: dict[str, object] = {"threads": threads, "amp": amp, "loss": loss, "sampling": sampling}
            options |= {"arch": changes, "init_seed": init_seed, "jitter": jitter}
            result = protocol.run(benchmark, out, models, split, epochs, only, windows, **options)
        # the table shows the models named (and the references); a report of all of them otherwise
        shown = [m for m in models if m in result]
        order = [*shown, *(r for r in protocol.REFERENCES if r in result)] if shown else None
        typer.echo(protocol.markdown(result, reference if reference in result else next(iter(result)), order))
        if plots:
            for path in protocol.curves(Path(out) / split, plots):
                console.print(str(path))
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


@benchmark_app.command("report")
def benchmark_report(
    runs: Annotated[list[str], typer.Argument(help="Evaluation folders (each with metrics.json).")],
    out: Annotated[str | None, typer.Option(help="Write the comparison as Markdown here.")] = None,
) -> None:
    """Side-by-side table of several evaluations, with each model's ratio to the first one."""
    from pepnet.model.evaluate import comparison_table

    text = comparison_table([*runs])
    if out:
        from pathlib import Path

        from pepnet.files import write_bytes_atomic

        write_bytes_atomic(Path(out), text.encode())
    typer.echo(text)


scene_app = typer.Typer(
    help="The scene benchmark: train on some paths through a scene, score on paths never seen.",
    no_args_is_help=True,
)
benchmark_app.add_typer(scene_app, name="scene")


@scene_app.command("build")
def scene_build(
    out: Annotated[str, typer.Argument(help="Folder for the scenes' paths.")] = "data/scenes",
    scene: Annotated[list[str] | None, typer.Option(help="Only these scenes; repeat the flag.")] = None,
    paths: Annotated[int | None, typer.Option(help="Training paths per scene (default: all 16).")] = None,
    duration: Annotated[float | None, typer.Option(help="Seconds per path (default 12).")] = None,
    motion_seed: Annotated[
        list[int] | None,
        typer.Option(help="Only the paths of these motion seeds (to build a scene in several processes)."),
    ] = None,
) -> None:
    """Simulate each scene's survey paths: its training paths and its held-out paths."""
    from pepnet.model import scene_benchmark as sb

    try:
        seconds = sb.PATH_DURATION_S if duration is None else duration
        for path in sb.build(out, scene, paths, seconds, only=motion_seed):
            console.print(str(path))
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


@scene_app.command("run")
def scene_run(
    scenes: Annotated[str, typer.Argument(help="The folder `pepnet benchmark scene build` wrote.")],
    scene: Annotated[str, typer.Option(help="The scene: shapes or poster.")] = "shapes",
    models: Annotated[list[str] | None, typer.Option("--model", help="Models to train; repeat.")] = None,
    paths: Annotated[int, typer.Option(help="K: training paths.")] = 16,
    windows_per_path: Annotated[
        int, typer.Option(help="Pose windows per training path, evenly spaced (0: all, 200 Hz).")
    ] = 400,
    epochs: Annotated[int, typer.Option()] = 10,
    seeds: Annotated[list[int] | None, typer.Option("--seed", help="Init seeds (spread); repeat.")] = None,
    jitter: Annotated[float, typer.Option(help="Noise std on the training points (augmentation).")] = 0.0,
    sampling: Annotated[str, typer.Option(help="fixed, or random (N of N + 1 each epoch).")] = "fixed",
    out: Annotated[str, typer.Option(help="Run folder: <scene>/<run>/.")] = "runs/scenes",
    threads: Annotated[int | None, typer.Option(help="Torch threads.")] = None,
) -> None:
    """Train each model on the first K paths, score it and the references on the held-out paths."""
    from pepnet.model import scene_benchmark as sb

    try:
        sb.references(scenes, out, scene, paths)
        for model in models or ["pepnet-tiny"]:
            for seed in seeds or [0]:
                spec = sb.RunSpec(model, paths, windows_per_path or None, epochs, seed, jitter, sampling)
                sb.run(scenes, out, scene, spec, threads)
        typer.echo(sb.markdown({scene: sb.report(out)[scene]}))
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None


@scene_app.command("score")
def scene_score(
    checkpoint: Annotated[str, typer.Argument(help="A checkpoint (as pepnet/assets/pepnet-tiny.pt).")],
    scenes: Annotated[str, typer.Option(help="What `pepnet benchmark scene build` wrote.")] = "data/scenes",
    scene: Annotated[str, typer.Option(help="The scene: shapes or poster.")] = "shapes",
) -> None:
    """A checkpoint's median errors and jitter on the scene's held-out paths, raw and filtered (JSON)."""
    import json

    from pepnet.model import scene_benchmark as sb

    try:
        result = sb.score(scenes, checkpoint, scene)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    typer.echo(json.dumps({k: result[k] for k in ("mean", "held_out", "jitter", "filtered")}, indent=2))


@scene_app.command("report")
def scene_report(
    out: Annotated[
        str, typer.Argument(help="The run folder of `pepnet benchmark scene run`.")
    ] = "runs/scenes",
    plots: Annotated[
        str | None, typer.Option(help="Write the error-against-distance plots and learning curves here.")
    ] = None,
) -> None:
    """The held-out and interpolation medians of every finished run and reference, per scene."""
    from pepnet.model import scene_benchmark as sb

    table = sb.report(out)
    if not table:
        raise typer.BadParameter(f"out: no finished runs under {out}")
    typer.echo(sb.markdown(table))
    if plots:
        for path in sb.plot_distance(out, plots) + sb.plot_curves(out, plots):
            console.print(str(path))


@app.command("export")
def export_model(
    checkpoint: Annotated[str, typer.Option(help="A checkpoint written by `pepnet train`.")],
    out: Annotated[str | None, typer.Option(help="The ONNX file to write.")] = None,
    triton_repo: Annotated[
        str | None, typer.Option(help="Also write a Triton model repository (DIR/pepnet/...) here.")
    ] = None,
    variant: Annotated[str | None, typer.Option(help="Refuse a checkpoint of any other variant.")] = None,
    max_batch_size: Annotated[int, typer.Option(help="Triton's max_batch_size.")] = 32,
    triton_kind: Annotated[
        str, typer.Option(help="Triton instances on the cpu, or on every gpu (onnxruntime's CUDA provider).")
    ] = "cpu",
    triton_instances: Annotated[int, typer.Option(help="Triton instances (per GPU with gpu).")] = 1,
    triton_threads: Annotated[
        int | None, typer.Option(help="onnxruntime intra-op threads per Triton instance (0: one per core).")
    ] = None,
) -> None:
    """Export a checkpoint to ONNX: events (x px, y px, t us) in, metres, radians and quaternion out."""
    import tempfile
    from pathlib import Path

    from pepnet.export import ExportError, export_onnx, write_triton_repo
    from pepnet.model.checkpoint import CheckpointError, load_checkpoint

    if out is None and triton_repo is None:
        raise typer.BadParameter("give --out, --triton-repo or both", param_hint="--out")
    try:
        ckpt = load_checkpoint(checkpoint)
        with tempfile.TemporaryDirectory() as tmp:
            model = export_onnx(ckpt, out or Path(tmp) / "model.onnx", variant=variant)
            if triton_repo:
                root = write_triton_repo(
                    model, triton_repo, max_batch_size, triton_kind, triton_instances, triton_threads
                )
                console.print(f"triton repository: {root}")
        if out:
            console.print(f"model: {model}")
    except (CheckpointError, ExportError) as err:
        raise typer.BadParameter(str(err)) from None


def _setting(name: str) -> str:
    """A `pepnet serve` flag's help from the setting itself (server/settings.py: the one place of
    the defaults)."""
    from pepnet.server.settings import ServerSettings

    field = ServerSettings.model_fields[name]
    return f"{field.description} (default: {field.default}; PEPNET_{name.upper()})"


@app.command()
def serve(
    model: Annotated[str | None, typer.Option(help=_setting("model"))] = None,
    host: Annotated[str | None, typer.Option(help=_setting("host"))] = None,
    http_port: Annotated[int | None, typer.Option(help=_setting("http_port"))] = None,
    grpc_port: Annotated[int | None, typer.Option(help=_setting("grpc_port"))] = None,
    max_batch: Annotated[int | None, typer.Option(help=_setting("max_batch"))] = None,
    max_queue_delay_us: Annotated[int | None, typer.Option(help=_setting("max_queue_delay_us"))] = None,
    threads: Annotated[int | None, typer.Option(help=_setting("intra_op_threads"))] = None,
    providers: Annotated[str | None, typer.Option(help=_setting("providers"))] = None,
    log_level: Annotated[str | None, typer.Option(help=_setting("log_level"))] = None,
) -> None:
    """Serve poses over REST and gRPC (settings: these flags, PEPNET_* variables, docs/SERVER.md)."""
    import os

    # grpc core prints its own (non-JSON) lines to stderr unless told not to before it loads
    os.environ.setdefault("GRPC_VERBOSITY", "NONE")
    from pydantic import ValidationError

    from pepnet.server.runner import serve as run_server
    from pepnet.server.settings import ServerSettings

    flags: dict[str, Any] = {
        "model": model,
        "host": host,
        "http_port": http_port,
        "grpc_port": grpc_port,
        "max_batch": max_batch,
        "max_queue_delay_us": max_queue_delay_us,
        "intra_op_threads": threads,
        "providers": providers,
        "log_level": log_level,
    }
    try:
        settings = ServerSettings(**{k: v for k, v in flags.items() if v is not None})
    except ValidationError as err:
        first = err.errors()[0]
        field = ".".join(map(str, first["loc"])) or "settings"
        hint = f" (flag --{field.replace('_', '-')} or PEPNET_{field.upper()})" if first["loc"] else ""
        message = first["msg"].removeprefix("Value error, ")
        _cannot_serve(f"{field}: {message}{hint}" if first["loc"] else message)
    raise typer.Exit(run_server(settings))


def _cannot_serve(error: str) -> NoReturn:
    """A setting that cannot serve: the server's one JSON log line `cannot serve` (stderr), exit 2."""
    import logging

    from pepnet.server import logs
    from pepnet.server.runner import EXIT_CONFIG

    logs.configure("info")
    logging.getLogger("pepnet.server").error("cannot serve", extra={"error": error})
    raise typer.Exit(EXIT_CONFIG)
