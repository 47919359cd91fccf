"""`pepnet train`: fit PEPNet (or the frame baseline) to event windows of one or more sequences.

The run, step by step:
1. every sequence is cut into windows of N + 1 events (`windows`: "pose", one
   per ground-truth pose as in the paper's protocol, or "stream", the
   server's consecutive windows; model/data/windows.py), optionally thinned
   to `max_windows` evenly spaced ones, labelled, and split into train / test
   (random or novel, docs/DESIGN.md, splits); a validation part is carved out of the
   training part, never out of the test part;
   with `sampling = "fixed"` a window's N points are those of the
   deterministic rule, and PEPNet's FPS / KNN indices are computed once per
   window (model/data/samples.py); "random" draws N of the N + 1 events anew
   each epoch and samples in every forward pass;
2. targets are standardised with the training windows' mean and std, which
   the checkpoint keeps (LabelStats);
3. Adam (lr 1e-3, weight decay 1e-4) with a cosine schedule over the epochs (per epoch)
   minimises the paper's loss (model/loss.py), optionally under bf16 autocast (`amp`);
4. after every epoch: validation, `last.pt`, and `best.pt` when the
   validation score (median translation m + median rotation rad, averaged
   over sequences, as the paper's Fig. 1 adds them) improved.

Several processes: on a CPU, `pepnet train` starts one process per core (at
most one per 16 windows of a batch), each with one thread, instead of one
process with a thread per core: the steps' small and medium operations
scale poorly over threads, so two 1-thread processes step faster than one
2-thread process (docs/RESULTS.md, training speed). `torchrun` starts them
itself, on one machine or several. Each process trains on its share of the
windows (DistributedSampler) in DistributedDataParallel, gloo on CPU and
nccl on GPU, and takes batch_size / processes windows of a step, so a step
is the same batch whatever the processes; BatchNorm's statistics are the
whole batch's (model/sync_batchnorm.py), so a step equals the one-process
step. Rank 0 validates (with every core) and writes the checkpoints.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.utils.data import ConcatDataset, DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from pepnet.files import write_bytes_atomic
from pepnet.model import kernels, memory, networks, sync_batchnorm
from pepnet.model.checkpoint import LabelStats, load_checkpoint, save_checkpoint
from pepnet.model.data.dataset import WindowDataset
from pepnet.model.data.samples import batch_samples
from pepnet.model.data.types import Sequence
from pepnet.model.data.windows import WindowLabels
from pepnet.model.loss import PoseLoss
from pepnet.model.train_config import TrainConfig

# ---------------------------------------------------------------- data


@dataclass
class SequenceSplit:
    """One sequence's windows and which of them train, validate and test."""

    name: str
    path: str
    sequence: Sequence
    bounds: np.ndarray  # [W, 2] event-index ranges
    labels: WindowLabels  # of the same W windows
    train: np.ndarray
    val: np.ndarray
    test: np.ndarray
    samples: list | None = None  # PEPNet's sampling indices of every window (model/data/samples.py)

    def summary(self) -> dict:
        return {
            "name": self.name,
            "path": self.path,
            "windows": len(self.bounds),
            "train": len(self.train),
            "val": len(self.val),
            "test": len(self.test),
        }


def thin(num_windows: int, max_windows: int | None) -> np.ndarray:
    """Indices of at most max_windows evenly spaced windows (all of them if None)."""
    if max_windows is None or num_windows <= max_windows:
        return np.arange(num_windows)
    return np.unique(np.linspace(0, num_windows - 1, max_windows).round().astype(np.int64))


def prepare_sequences(cfg: TrainConfig) -> list[SequenceSplit]:
    """Windows, labels and the train / validation / test parts of every sequence of cfg.

    Windows whose last event lies outside the ground truth's time span have no
    true label and are left out before thinning and splitting.
    """
    from pepnet.model.data.ijrr import load_sequence
    from pepnet.model.data.windows import carve_validation, cut, label_windows, novel_split, random_split

    if not cfg.sequences:
        raise ValueError("sequences: give at least one sequence folder or zip")
    out = []
    for k, path in enumerate(cfg.sequences):
        seq = load_sequence(path)
        if seq.trajectory is None:
            raise ValueError(f"sequence: {path} has no groundtruth.txt, so it cannot train or be evaluated")
        bounds = cut(seq, cfg.num_points, cfg.windows)
        labels = label_windows(seq, bounds)  # all windows: the cached labels stay valid
        keep = np.flatnonzero(labels.valid)
        keep = keep[thin(len(keep), cfg.max_windows)]
        if len(keep) < 10:
            raise ValueError(
                f"sequence: {path} has {len(keep)} labelled windows of {cfg.num_points + 1} events"
            )
        bounds, labels = bounds[keep], _take(labels, keep)
        if cfg.split == "random":
            train, test = random_split(len(bounds), seed=cfg.seed + k, test_fraction=cfg.test_fraction)
        else:
            train, test = novel_split(len(bounds), test_fraction=cfg.test_fraction)
        train, val = carve_validation(train, fraction=cfg.val_fraction, seed=cfg.seed + k)
        out.append(SequenceSplit(seq.name, str(path), seq, bounds, labels, train, val, test))
    return out


def _take(labels, rows: np.ndarray):
    """The WindowLabels of some windows only."""
    return replace(labels, **{f.name: getattr(labels, f.name)[rows] for f in fields(labels)})


def targets(labels) -> np.ndarray:
    """[W, 6] regression targets (translation m, unwrapped Euler rad) of WindowLabels."""
    return labels.targets.astype(np.float64)


def label_stats(splits: list[SequenceSplit]) -> LabelStats:
    """Mean and std of the training windows' targets, over all sequences."""
    t = np.concatenate([targets(s.labels)[s.train] for s in splits])
    std = np.maximum(t.std(axis=0), 1e-6)  # a constant target (a pure rotation's position) stays finite
    return LabelStats(mean=t.mean(axis=0).tolist(), std=std.tolist())


class FrameDataset(Dataset):
    """A WindowDataset's windows as event-count images (all N + 1 events), for the frame baseline."""

    def __init__(self, windows, config):
        self.windows, self.config = windows, config
        self.targets = torch.from_numpy(windows.targets)

    def __len__(self) -> int:
        return len(self.windows)

    def set_epoch(self, epoch: int) -> None:
        self.windows.set_epoch(epoch)

    def __getitem__(self, k: int) -> dict:
        from pepnet.model.baseline import event_frame

        ev = self.windows.window_events(k)
        frame = torch.from_numpy(event_frame(ev.x, ev.y, ev.p, self.config))
        return {"frames": frame, "target": self.targets[k], "index": self.windows.window_index(k)}


def window_dataset(
    network: nn.Module, split: SequenceSplit, part: str, *, training: bool, seed: int, sampling: str = "fixed"
) -> Dataset:
    """The windows of one part (train, val or test) of a sequence, in the form the network reads.

    Training windows are drawn at random only with sampling="random"; the others use the
    deterministic rule and, once `attach_samples` ran, carry their precomputed sampling indices.
    """
    random_sampling = training and sampling == "random"
    windows = WindowDataset(
        split.sequence,
        split.bounds,
        split.labels,
        getattr(split, part),
        random_sampling=random_sampling,
        seed=seed,
        samples=None if random_sampling else split.samples,
    )
    if networks.input_key(network) == "frames":
        return FrameDataset(windows, network.config)
    return windows


def attach_samples(network: nn.Module, splits: list[SequenceSplit]) -> None:
    """Compute (or load from the cache) PEPNet's sampling indices of every window of every split."""
    from pepnet.model.data.samples import window_samples
    from pepnet.model.pepnet import PEPNet

    if isinstance(network, PEPNet):
        for s in splits:
            s.samples = window_samples(s.sequence, s.bounds, network.config)


# ---------------------------------------------------------------- processes


@dataclass
class Processes:
    rank: int = 0
    world: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    @property
    def main(self) -> bool:
        return self.rank == 0


def _on_cuda(device: str) -> bool:
    """Whether a run with the `device` setting trains on a GPU."""
    return torch.cuda.is_available() if device == "auto" else device == "cuda"


def start_processes(device: str) -> Processes:
    """This process's place: one process, or one of torchrun's (WORLD_SIZE, RANK, LOCAL_RANK set)."""
    cuda = _on_cuda(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return Processes(device=torch.device("cuda" if cuda else "cpu"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if cuda:
        torch.cuda.set_device(local)
    dist.init_process_group("nccl" if cuda else "gloo")
    return Processes(dist.get_rank(), world, torch.device(f"cuda:{local}" if cuda else "cpu"))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


# ---------------------------------------------------------------- training


@dataclass
class Run:
    """What a training run holds from epoch to epoch."""

    cfg: TrainConfig
    procs: Processes
    splits: list[SequenceSplit]
    stats: LabelStats
    network: nn.Module  # the network itself, whose weights the checkpoints hold
    model: nn.Module  # what the steps call: the network, or its DistributedDataParallel wrapper
    optimiser: torch.optim.Optimizer
    scheduler: torch.optim.lr_scheduler.LambdaLR
    parts: list  # the training datasets (WindowDataset or FrameDataset), which draw anew each epoch
    sampler: DistributedSampler
    loader: DataLoader
    val_sets: dict[str, Dataset]
    summary: dict  # what the checkpoints record of the data (_data_summary)
    standard: tuple[torch.Tensor, torch.Tensor]  # the targets' mean and std, on the device
    loss_fn: PoseLoss
    start: int = 1
    best: float = float("inf")
    history: list[dict] = field(default_factory=list)


def train(cfg: TrainConfig) -> nn.Module:
    """Run the training described by cfg; returns the trained network (the last epoch's weights).

    The checkpoints are in cfg.out: last.pt after every epoch, best.pt for the best validation score.
    """
    world = local_processes(cfg)
    if world > 1 and "WORLD_SIZE" not in os.environ:
        return _train_in_processes(cfg, world)
    return _train_here(cfg, cfg.threads)


def local_processes(cfg: TrainConfig) -> int:
    """How many processes `train` starts on this machine: cfg.processes, else one per core (CPU
    only) with at least 16 windows each, a divisor of the batch so that each takes as many."""
    if cfg.processes is not None:
        return cfg.processes
    if _on_cuda(cfg.device):
        return 1
    cores = len(os.sched_getaffinity(0))
    fits = [n for n in range(2, cores + 1) if cfg.batch_size % n == 0 and cfg.batch_size // n >= 16]
    return max(fits, default=1)


def _train_in_processes(cfg: TrainConfig, world: int) -> nn.Module:
    """train(cfg) in `world` local processes of one thread (gloo on loopback); returns last.pt's network."""
    import torch.multiprocessing as mp

    context = mp.get_context("spawn")
    errors = context.SimpleQueue()
    args = (cfg, world, free_port(), errors, sync_batchnorm.LocalExchange(world, context))
    try:
        mp.start_processes(_process_main, args=args, nprocs=world, start_method="spawn")
    except mp.ProcessRaisedException:
        if not errors.empty():  # a process's own error (bad data, bad settings), with its message
            usage, message = errors.get()
            raise (ValueError if usage else RuntimeError)(message) from None
        raise
    return load_checkpoint(Path(cfg.out) / "last.pt").build_model()


def _process_main(
    rank: int, cfg: TrainConfig, world: int, port: int, errors, exchange: sync_batchnorm.LocalExchange
) -> None:
    os.environ |= {
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
        "WORLD_SIZE": str(world),
        "RANK": str(rank),
        "LOCAL_RANK": str(rank),
    }
    sync_batchnorm.use_local(exchange)
    try:
        _train_here(cfg, threads=1)
    except Exception as err:
        errors.put((isinstance(err, ValueError), str(err)))
        raise


def free_port() -> int:
    """A free TCP port on loopback, for the processes' rendezvous."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _train_here(cfg: TrainConfig, threads: int | None) -> nn.Module:
    """This process's part of the training: all of it, or one rank's under DDP."""
    memory.keep_freed_memory()  # a step's tensors reuse the last step's pages (model/memory.py)
    if not _on_cuda(cfg.device):
        kernels.available()  # built (or found built) before the first step, not inside it
    procs = start_processes(cfg.device)
    try:
        if threads:
            torch.set_num_threads(threads)
        run = set_up(cfg, procs)
        for epoch in range(run.start, cfg.epochs + 1):
            record = fit_epoch(run, epoch)
            if procs.main:
                end_epoch(run, record)
            if procs.world > 1:
                dist.barrier()
        return run.network
    finally:
        if procs.world > 1:
            dist.destroy_process_group()


def set_up(cfg: TrainConfig, procs: Processes) -> Run:
    """Windows and their parts, the network, its optimiser and schedule (resumed if asked), the loaders."""
    splits = prepare_sequences(cfg)
    stats = label_stats(splits)
    seed_everything(cfg.run_seed)  # the same initial weights in every process
    network = networks.create(cfg.model, splits[0].sequence.sensor, cfg.num_points, cfg.arch).to(procs.device)
    if procs.world > 1 and cfg.sync_batchnorm:
        network = sync_batchnorm.convert(network)  # the statistics of the whole step's batch
    attach_samples(network, splits)
    # fused: one kernel per step for all parameters instead of a dozen per tensor
    optimiser = torch.optim.Adam(network.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    # Cosine in closed form of (epoch, epochs): a run resumed with more epochs follows the longer curve.
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimiser, lambda e: 0.5 * (1 + math.cos(math.pi * e / cfg.epochs))
    )
    start, best, history = 1, float("inf"), list[dict]()
    if cfg.resume:
        start, best, history = _resume(cfg.resume, network, optimiser, scheduler, stats)
    model: nn.Module = network
    if procs.world > 1:
        model = sync_batchnorm.data_parallel(
            network, device_ids=[procs.device] if procs.device.type == "cuda" else None
        )
    parts = [
        window_dataset(network, s, "train", training=True, seed=cfg.run_seed + k, sampling=cfg.sampling)
        for k, s in enumerate(splits)
    ]
    train_set: ConcatDataset = ConcatDataset(parts)
    sampler: DistributedSampler = DistributedSampler(
        train_set, procs.world, procs.rank, shuffle=True, seed=cfg.run_seed
    )
    if cfg.batch_size % procs.world or cfg.batch_size // procs.world < 2:
        raise ValueError(
            f"batch_size: must be a multiple of the {procs.world} processes with at least 2 windows "
            f"each (BatchNorm), got {cfg.batch_size}"
        )
    batch = min(cfg.batch_size // procs.world, len(sampler))
    if batch < 2:
        raise ValueError(
            f"sequences: {len(train_set)} training windows are too few for {procs.world} processes"
        )
    loader = DataLoader(train_set, batch, sampler=sampler, drop_last=True, num_workers=cfg.num_workers)
    val_sets = {s.name: window_dataset(network, s, "val", training=False, seed=0) for s in splits}
    if procs.main:
        Path(cfg.out).mkdir(parents=True, exist_ok=True)
        print(
            f"train: {len(train_set)} windows, {sum(len(s.val) for s in splits)} validation, "
            f"{procs.world} process(es) on {procs.device}, model {cfg.model}",
            flush=True,
        )
    mean = torch.tensor(stats.mean, dtype=torch.float32, device=procs.device)
    std = torch.tensor(stats.std, dtype=torch.float32, device=procs.device)
    return Run(
        cfg=cfg,
        procs=procs,
        splits=splits,
        stats=stats,
        network=network,
        model=model,
        optimiser=optimiser,
        scheduler=scheduler,
        parts=parts,
        sampler=sampler,
        loader=loader,
        val_sets=val_sets,
        summary=_data_summary(cfg, splits, splits[0].sequence.sensor),
        standard=(mean, std),
        loss_fn=PoseLoss(cfg.alpha, cfg.beta, cfg.loss),
        start=start,
        best=best,
        history=history,
    )


def fit_epoch(run: Run, epoch: int) -> dict:
    """One pass over this process's share of the training windows, then the schedule's step."""
    cfg = run.cfg
    run.sampler.set_epoch(epoch)
    for part in run.parts:
        part.set_epoch(epoch)  # fresh random draws of N events, reproducible
    torch.manual_seed(cfg.run_seed * 1000 + epoch)  # dropout: the same per epoch, resumed or not
    record = {"epoch": epoch, "lr": run.optimiser.param_groups[0]["lr"]}
    record |= _train_epoch(run, run.loader, f"epoch {epoch}/{cfg.epochs}")
    run.scheduler.step()
    return record


def end_epoch(run: Run, record: dict) -> None:
    """Validate, keep the history, write last.pt (and best.pt when validation improved), report."""
    from pepnet.model.evaluate import validate

    cfg, out = run.cfg, Path(run.cfg.out)
    threads = torch.get_num_threads()
    if run.procs.world > 1 and run.procs.device.type == "cpu":
        torch.set_num_threads(threads * run.procs.world)  # the other processes wait for this one
    try:
        val = validate(run.network, run.val_sets, run.splits, run.stats, cfg.batch_size, run.procs.device)
    finally:
        torch.set_num_threads(threads)
    run.history.append(record | val)
    improved = val["score"] < run.best
    run.best = min(run.best, val["score"])
    extra = {
        "epoch": record["epoch"],
        "optimizer": run.optimiser.state_dict(),
        "scheduler": run.scheduler.state_dict(),
        "best_score": run.best,
        "history": run.history,
        "train_config": asdict(cfg),
    }
    ckpt = networks.to_checkpoint(run.network, run.stats, run.summary, extra)
    save_checkpoint(out / "last.pt", ckpt)
    if improved:
        save_checkpoint(out / "best.pt", ckpt)
    write_bytes_atomic(out / "history.json", json.dumps(run.history, indent=2).encode())
    print(
        f"epoch {record['epoch']}: train loss {record['train_loss']:.4f} "
        f"({record['windows_per_s']:.1f} windows/s), "
        f"val {val['median_translation_m']:.4f} m {val['median_rotation_deg']:.2f} deg"
        f"{' (best)' if improved else ''}",
        flush=True,
    )


def _train_epoch(run: Run, batches: Iterable[dict], desc: str) -> dict:
    """Steps over batches (an epoch: run.loader): the mean loss and the throughput of all processes."""
    cfg, procs = run.cfg, run.procs
    key, (mean, std) = networks.input_key(run.network), run.standard
    total, seen, t0 = 0.0, 0, time.perf_counter()
    bar = tqdm(batches, desc=desc, unit="batch", disable=not procs.main, mininterval=2)
    for item in bar:
        x = item[key].to(procs.device)
        if cfg.jitter:
            x = x + cfg.jitter * torch.randn_like(x)  # seeded per epoch in fit_epoch, so resumed runs agree
        target = (item["target"].to(procs.device) - mean) / std
        with torch.autocast(procs.device.type, dtype=torch.bfloat16, enabled=cfg.amp):
            pred = run.model(x, *batch_samples(item, procs.device))
        loss = run.loss_fn(pred.float(), target)
        run.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        run.optimiser.step()
        total += loss.item() * len(x)
        seen += len(x)
        bar.set_postfix(
            loss=f"{total / seen:.4f}", win_s=f"{seen * procs.world / (time.perf_counter() - t0):.1f}"
        )
    seconds = time.perf_counter() - t0
    if procs.world > 1:  # the loss over every process's windows
        sums = torch.tensor([total, seen], dtype=torch.float64, device=procs.device)
        dist.all_reduce(sums)
        total, seen = sums.tolist()
    return {
        "train_loss": total / max(seen, 1),
        "seconds": seconds,
        "windows_per_s": seen / seconds,
    }


def _data_summary(cfg: TrainConfig, splits: list[SequenceSplit], sensor) -> dict:
    """What the checkpoint was trained on: enough to re-derive its test windows (pepnet evaluate)."""
    return {
        "model": cfg.model,
        "split": cfg.split,
        "windows": cfg.windows,
        "test_fraction": cfg.test_fraction,
        "val_fraction": cfg.val_fraction,
        "max_windows": cfg.max_windows,
        "seed": cfg.seed,
        "num_points": cfg.num_points,
        "sensor": list(sensor),
        "sequences": [s.summary() for s in splits],
        "scene": _common_scene(splits),
    }


def _common_scene(splits: list[SequenceSplit]) -> dict | None:
    """The simulated scene that every training sequence shows (paths through one room): its texture,
    scene seed and the paths' motions and motion seeds; None for recordings or several scenes."""
    from pepnet.model.simulator.simulate import recorded_scene

    recorded = [r for s in splits if (r := recorded_scene(s.path)) is not None]
    scenes = {(r["texture"], r["scene_seed"]) for r in recorded}
    if len(recorded) != len(splits) or len(scenes) != 1:
        return None
    texture, scene_seed = scenes.pop()
    paths = [{"motion": r["motion"], "motion_seed": r["motion_seed"]} for r in recorded]
    return {"texture": texture, "scene_seed": scene_seed, "paths": paths}


def _resume(path: str, network, optimiser, scheduler, stats: LabelStats) -> tuple[int, float, list]:
    ckpt = load_checkpoint(path)
    if not np.allclose(ckpt.label_stats.mean, stats.mean) or not np.allclose(ckpt.label_stats.std, stats.std):
        raise ValueError(f"resume: {path} was trained on other windows (label statistics differ)")
    if "optimizer" not in ckpt.extra:
        raise ValueError(f"resume: {path} holds no training state (optimizer, epoch)")
    network.load_state_dict(ckpt.state_dict)
    optimiser.load_state_dict(ckpt.extra["optimizer"])
    scheduler.load_state_dict(ckpt.extra["scheduler"])
    for group, base in zip(optimiser.param_groups, scheduler.base_lrs, strict=True):
        group["lr"] = base * scheduler.lr_lambdas[0](scheduler.last_epoch)  # this run's schedule
    return int(ckpt.extra["epoch"]) + 1, float(ckpt.extra["best_score"]), list(ckpt.extra["history"])


def resume_config(path: str | Path, **overrides: object) -> TrainConfig:
    """The settings a checkpoint was trained with, for `--resume`; overrides that are not None win."""
    ckpt = load_checkpoint(path)
    saved = ckpt.extra.get("train_config")
    if not isinstance(saved, dict):
        raise ValueError(f"resume: {path} holds no training settings")
    return TrainConfig(
        **{**saved, "resume": str(path), **{k: v for k, v in overrides.items() if v is not None}}
    )
