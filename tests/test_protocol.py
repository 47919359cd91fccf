"""The paper's protocol: pose windows, cached sampling indices, per-sequence runs and their references."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from train_support import tiny_sequence

from pepnet.events import window_points
from pepnet.model import benchmark, networks, protocol
from pepnet.model.config import get_config
from pepnet.model.data import samples as samples_module
from pepnet.model.data.ijrr import load_sequence
from pepnet.model.data.samples import as_samples, window_samples
from pepnet.model.data.windows import pose_windows
from pepnet.model.loss import PoseLoss
from pepnet.model.pepnet import PEPNet
from pepnet.model.train import TrainConfig, attach_samples, prepare_sequences, window_dataset


def _points(seq, bounds) -> torch.Tensor:
    w, h = seq.sensor
    ev = seq.events
    return torch.from_numpy(
        np.stack([window_points(ev.t[a:b], ev.x[a:b], ev.y[a:b], 1024, w, h) for a, b in bounds])
    )


@pytest.mark.parametrize("t_scale", [1.0, 2.0])  # t weighed (an ablation): its own cache entry
def test_cached_sampling_indices_are_those_of_the_forward_pass_and_load_from_the_cache(
    monkeypatch, t_scale
) -> None:
    seq = load_sequence(tiny_sequence())
    bounds = pose_windows(seq, 1024)[:5]
    config = dataclasses.replace(get_config("pepnet-tiny"), t_scale=t_scale)
    cached = window_samples(seq, bounds, config, batch_size=2)  # two batches and a remainder
    assert all(a.dtype == np.int16 and len(a) == 5 for a in cached)
    want = PEPNet(config).sample(_points(seq, bounds))
    for (c, n), (gc, gn) in zip(want, as_samples([torch.from_numpy(a) for a in cached]), strict=True):
        assert torch.equal(c, gc) and torch.equal(n, gn)

    monkeypatch.setattr(samples_module, "sample_stages", lambda *a: pytest.fail("recomputed"))
    again = window_samples(seq, bounds, config)
    assert all(np.array_equal(a, b) for a, b in zip(cached, again, strict=True))


def test_forward_with_given_samples_equals_forward_sampling_itself() -> None:
    seq = load_sequence(tiny_sequence())
    points = _points(seq, pose_windows(seq, 1024)[:3])
    torch.manual_seed(0)
    net = PEPNet(get_config("pepnet-tiny")).eval()
    with torch.no_grad():
        assert torch.equal(net(points), net(points, net.sample(points)))


def test_fixed_sampling_datasets_carry_the_indices_and_random_ones_do_not() -> None:
    cfg = TrainConfig(sequences=[str(tiny_sequence())], max_windows=20)
    splits = prepare_sequences(cfg)
    net = networks.create("pepnet-tiny", (240, 180), 1024)
    attach_samples(net, splits)
    fixed = window_dataset(net, splits[0], "train", training=True, seed=0, sampling="fixed")
    drawn = window_dataset(net, splits[0], "train", training=True, seed=0, sampling="random")
    assert len(fixed[0]["samples"]) == 6 and "samples" not in drawn[0]
    test_item = window_dataset(net, splits[0], "test", training=False, seed=0, sampling="random")[0]
    assert "samples" in test_item  # evaluation is deterministic whatever the training drew
    cnn = networks.create("baseline-tiny", (240, 180), 1024)
    attach_samples(cnn, splits)  # a frame network needs no indices: the splits keep theirs
    assert "frames" in window_dataset(cnn, splits[0], "train", training=True, seed=0)[0]


def test_parameter_matched_baseline_lands_on_pepnet_tinys_count() -> None:
    def count(m: torch.nn.Module) -> int:
        return sum(p.numel() for p in m.parameters())

    tiny = count(networks.create("pepnet-tiny", (240, 180), 1024))
    matched = count(networks.create("baseline-tiny", (240, 180), 1024))
    assert abs(matched - tiny) / tiny < 0.01
    assert count(networks.create("baseline", (240, 180), 1024)) > 5 * tiny


def test_mse_loss_squares_the_norms() -> None:
    pred, target = torch.zeros(2, 6), torch.tensor([[3.0, 4, 0, 0, 0, 1], [0, 0, 1, 2, 0, 0]])
    assert PoseLoss(kind="norm")(pred, target).item() == pytest.approx((0.5 * 5 + 0.5 * 1 + 0.5 + 1) / 2)
    assert PoseLoss(kind="mse")(pred, target).item() == pytest.approx((0.5 * 25 + 0.5 + 0.5 + 2) / 2)
    with pytest.raises(ValueError, match="loss: must be one of"):
        PoseLoss(kind="l1")


def test_nearest_in_time_matches_a_brute_force_search() -> None:
    rng = np.random.default_rng(3)
    t_end = np.sort(rng.integers(0, 10_000, 200))
    order = rng.permutation(200)
    seen, queries = order[:140], order[140:]
    got = protocol.nearest_in_time(t_end, seen, queries)
    gap = np.abs(t_end[queries][:, None] - t_end[seen][None, :])
    assert np.array_equal(np.abs(t_end[got] - t_end[queries]), gap.min(axis=1))
    assert set(got.tolist()) <= set(seen.tolist())


def test_protocol_trains_one_network_per_sequence_and_model_and_resumes(tmp_path: Path, monkeypatch) -> None:
    bench = tmp_path / "bench"
    benchmark.build(bench, duration_s=0.4, only=["shapes_6dof"])
    out = tmp_path / "runs"
    options = {"batch_size": 8, "threads": 1}
    result = protocol.run(bench, out, ["baseline-tiny", "pepnet-tiny"], "random", 1, **options)
    assert set(result) == {"baseline-tiny", "pepnet-tiny", "constant", "nearest-window"}
    for model in ("baseline-tiny", "pepnet-tiny"):
        run = out / "random" / model / "shapes_6dof"
        report = json.loads((run / "metrics.json").read_text())
        summary = torch.load(run / "best.pt", weights_only=True)["data_summary"]
        assert summary["windows"] == "pose" and [s["name"] for s in summary["sequences"]] == ["shapes_6dof"]
        assert report["sequences"]["shapes_6dof"]["windows"] == summary["sequences"][0]["test"]
    # the floor of a lookup in time is far below a constant guess on a smooth trajectory
    floor, constant = result["nearest-window"]["mean"], result["constant"]["mean"]
    assert floor["median_translation_m"] < constant["median_translation_m"]
    table = protocol.markdown(result, "baseline-tiny")
    assert "| shapes_6dof |" in table and "ratio to baseline-tiny | 1.00x | 1.00x" in table
    assert "| sequences better than baseline-tiny (m + rad) | 0 of 1 |" in table  # not better than itself
    floor_only = protocol.markdown(result, "constant", ["nearest-window", "constant"])
    assert "| sequences better than constant (m + rad) | 1 of 1 |" in floor_only

    (figure,) = protocol.curves(out / "random", tmp_path / "plots")
    assert figure.name == "curves_shapes_6dof.png" and figure.stat().st_size > 10_000

    monkeypatch.setattr("pepnet.model.train.train", lambda cfg: pytest.fail("trained again"))
    assert protocol.run(bench, out, ["baseline-tiny", "pepnet-tiny"], "random", 1, **options) == result


def test_protocol_command_applies_arch_window_and_jitter_changes(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from pepnet.cli import app

    bench = tmp_path / "bench"
    benchmark.build(bench, duration_s=0.4, only=["shapes_6dof"])
    args = [
        "benchmark",
        "protocol",
        str(bench),
        "--model",
        "pepnet-tiny",
        "--epochs",
        "1",
        "--windows",
        "stream",
    ]
    args += ["--out", str(tmp_path / "runs"), "--threads", "1", "--jitter", "0.002"]
    args += ["--arch", "pool=max", "--arch", "k=16"]
    done = CliRunner().invoke(app, args)
    assert done.exit_code == 0, done.output
    run = tmp_path / "runs/random/pepnet-tiny/shapes_6dof"
    ckpt = torch.load(run / "best.pt", weights_only=True)
    assert (ckpt["config"]["pool"], ckpt["config"]["k"], ckpt["config"]["temporal"]) == ("max", 16, "lstm")
    assert ckpt["data_summary"]["windows"] == "stream" and ckpt["extra"]["train_config"]["jitter"] == 0.002
    # the references are scored on the same (stream) test windows as the network
    tested = json.loads((run / "metrics.json").read_text())["sequences"]["shapes_6dof"]["windows"]
    constant = tmp_path / "runs/random/constant/shapes_6dof/metrics.json"
    assert json.loads(constant.read_text())["sequences"]["shapes_6dof"]["windows"] == tested
    refused = CliRunner().invoke(app, [*args[:-4], "--arch", "pool"])
    assert refused.exit_code == 2 and "arch: must be KEY=VALUE, got 'pool'" in refused.output
