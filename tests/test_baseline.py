"""The frame baseline: event-count images and the CNN, stored in the one checkpoint format."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from support import load_ijrr_slice

from pepnet.export import export_onnx
from pepnet.model import networks
from pepnet.model.baseline import BaselineConfig, PoseCNN, event_frame
from pepnet.model.checkpoint import CheckpointError, LabelStats, load_checkpoint, save_checkpoint


def test_event_frame_counts_events_per_cell_and_polarity() -> None:
    config = BaselineConfig(downsample=2)
    x = np.array([0, 1, 1, 239, 100], np.uint16)
    y = np.array([0, 1, 0, 179, 51], np.uint16)
    p = np.array([1, 1, 0, 0, 1], np.uint8)
    frame = event_frame(x, y, p, config)
    assert frame.shape == (2, 90, 120) and frame.dtype == np.float32
    assert frame[1, 0, 0] == 2  # (0, 0) and (1, 1) share a 2 x 2 cell
    assert frame[0, 0, 0] == 1
    assert frame[0, 89, 119] == 1 and frame[1, 25, 50] == 1
    assert frame.sum() == 5


def test_event_frame_of_a_real_window_keeps_every_event() -> None:
    ev = load_ijrr_slice("shapes_rotation")
    full = event_frame(ev["x"][:1025], ev["y"][:1025], ev["p"][:1025], BaselineConfig(downsample=1))
    assert full.shape == (2, 180, 240) and full.sum() == 1025
    assert full[1].sum() == int(ev["p"][:1025].sum())
    # odd sizes round up: 240 x 180 by 7 -> 35 x 26 cells
    assert BaselineConfig(downsample=7).image_size == (26, 35)


def test_cnn_output_depends_on_where_events_are() -> None:
    torch.manual_seed(0)
    net = PoseCNN(BaselineConfig()).eval()
    frames = torch.zeros(2, 2, 90, 120)
    frames[0, 1, 10:20, 10:20] = 1  # the same blob, left and right
    frames[1, 1, 10:20, 100:110] = 1
    out = net(frames)
    assert out.shape == (2, 6)
    assert not torch.allclose(out[0], out[1])


def test_baseline_checkpoint_round_trip_with_weights_only(tmp_path) -> None:
    net = networks.create("baseline", (240, 180), 1024).eval()
    stats = LabelStats(mean=[0.0] * 6, std=[1.0] * 6)
    save_checkpoint(tmp_path / "b.pt", networks.to_checkpoint(net, stats, {"split": "random"}, {"epoch": 3}))
    ckpt = load_checkpoint(tmp_path / "b.pt")
    again = ckpt.build_model().eval()
    assert isinstance(again, PoseCNN) and networks.input_key(again) == "frames"
    assert again.config == net.config and ckpt.extra["epoch"] == 3
    frames = torch.rand(3, 2, 90, 120)
    torch.testing.assert_close(again(frames), net(frames), rtol=0, atol=0)


def test_pepnet_checkpoint_round_trip(tmp_path) -> None:
    net = networks.create("pepnet-tiny", (346, 260), 512).eval()
    assert net.config.sensor == (346, 260) and net.config.num_points == 512
    stats = LabelStats(mean=[1.0] * 6, std=[2.0] * 6)
    save_checkpoint(tmp_path / "p.pt", networks.to_checkpoint(net, stats, {}))
    again = load_checkpoint(tmp_path / "p.pt").build_model().eval()
    assert networks.input_key(again) == "points"
    points = torch.rand(2, 512, 3).sort(dim=1).values
    torch.testing.assert_close(again(points), net(points), rtol=0, atol=0)


def test_a_checkpoint_names_its_network_and_holds_that_networks_own_config(tmp_path) -> None:
    # A baseline on windows smaller than PEPNet's 512 centroids: its config is its own, not a PEPNet's.
    net = networks.create("baseline-tiny", (240, 180), 256).eval()
    stats = LabelStats(mean=[0.0] * 6, std=[1.0] * 6)
    save_checkpoint(tmp_path / "b.pt", networks.to_checkpoint(net, stats, {}))
    ckpt = load_checkpoint(tmp_path / "b.pt")
    assert ckpt.network == "baseline" and ckpt.config == net.config and ckpt.config.num_points == 256
    assert isinstance(ckpt.build_model(), PoseCNN)
    with pytest.raises(CheckpointError, match="holds the frame baseline"):
        ckpt.build_pepnet()
    with pytest.raises(CheckpointError, match="holds the frame baseline"):
        export_onnx(ckpt, tmp_path / "b.onnx")

    # A file written before the "network" key (config a PEPNet stand-in, the CNN's in extra) still loads.
    payload = torch.load(tmp_path / "b.pt", weights_only=True)
    legacy = {k: v for k, v in payload.items() if k != "network"}
    legacy["config"] = {"name": "posenet-baseline", "sensor": [240, 180], "num_points": 1024}
    legacy["extra"] = {"baseline": payload["config"], "epoch": 1}
    torch.save(legacy, tmp_path / "old.pt")
    old = load_checkpoint(tmp_path / "old.pt")
    assert old.network == "baseline" and old.config == net.config and old.extra == {"epoch": 1}
