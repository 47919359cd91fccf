"""The PEPNet network: sizes, shapes, gradients, determinism, time order, learning."""

from __future__ import annotations

import pytest
import torch
from support import random_windows, real_windows

from pepnet.model.config import VARIANTS, PEPNetConfig, get_config
from pepnet.model.info import count_macs, count_parameters
from pepnet.model.pepnet import PEPNet, build

torch.set_num_threads(1)

# Table 1 of the paper: parameters and multiply-accumulates per window.
PAPER = {"pepnet": (0.774e6, 0.459e9), "pepnet-tiny": (0.064e6, 0.033e9)}


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_sizes_match_the_paper(variant):
    model = build(variant)
    params, macs = PAPER[variant]
    assert abs(count_parameters(model) / params - 1) <= 0.02
    assert abs(count_macs(model) / macs - 1) <= 0.10


def test_macs_are_measured_not_formula():
    """Halving the points of stage 1 must change the measured count."""
    small = PEPNetConfig(name="half", widths=(16, 32, 64), centroids=(256, 256, 128))
    assert count_macs(PEPNet(small)) < count_macs(build("pepnet-tiny"))


@pytest.mark.parametrize("batch", [1, 4])
def test_output_shape(batch):
    model = build("pepnet-tiny").eval()
    pose, attention = model.forward_with_attention(torch.from_numpy(random_windows(batch)))
    assert pose.shape == (batch, 6)
    assert attention.shape == (batch, 128)
    torch.testing.assert_close(attention.sum(dim=1), torch.ones(batch))


def test_gradients_reach_every_parameter():
    model = build("pepnet-tiny").train()
    model(torch.from_numpy(random_windows(4))).square().sum().backward()
    # A softmax ignores a shift of its scores, and BatchNorm a shift of its input, so the bias of each
    # attention score layer and of each Linear before a BatchNorm has an exact-zero gradient in exact
    # arithmetic (what is left is rounding, or none): it must be reached, not moved.
    shift_invariant = {n for n in dict(model.named_parameters()) if n.endswith(("score.bias", "linear.bias"))}
    assert shift_invariant and all(model.get_parameter(n).grad is not None for n in shift_invariant)
    missing = [
        n
        for n, p in model.named_parameters()
        if n not in shift_invariant and (p.grad is None or not torch.any(p.grad != 0))
    ]
    assert missing == []


def test_eval_is_deterministic_and_batch_independent():
    model = build("pepnet-tiny").eval()
    pts = torch.from_numpy(real_windows(4))
    with torch.no_grad():
        a, b = model(pts), model(pts)
        single = torch.cat([model(pts[i : i + 1]) for i in range(4)])
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    torch.testing.assert_close(a, single, rtol=1e-5, atol=1e-5)


def test_not_permutation_invariant():
    """The network reads points in time order; shuffling them changes the pose."""
    torch.manual_seed(0)
    model = build("pepnet-tiny").eval()
    pts = torch.from_numpy(real_windows(1))
    shuffled = pts[:, torch.randperm(pts.shape[1])]
    with torch.no_grad():
        assert (model(pts) - model(shuffled)).abs().max() > 1e-4


def test_variant_names():
    assert get_config("pepnet-tiny").widths == (16, 32, 64)
    with pytest.raises(ValueError, match="variant"):
        get_config("pepnet-huge")


def test_overfits_eight_windows():
    """PEPNet-tiny drives its loss on 8 windows down by at least 10x."""
    torch.manual_seed(0)
    model = build(get_config("pepnet-tiny"))
    model.head[3].p = 0.0  # no dropout: we measure fitting, not regularisation
    pts = torch.from_numpy(random_windows(8, seed=3))
    target = torch.randn(8, 6)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    losses = []
    for _ in range(40):
        opt.zero_grad()
        loss = (model(pts) - target).square().mean()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert min(losses[-10:]) < losses[0] / 10


def test_ablation_max_pool_takes_the_largest_neighbour_feature():
    """pool = "max" pools the K neighbours with PointNet's max: unchanged by their order, unlike attention."""
    stage = PEPNet(PEPNetConfig(name="max", widths=(16, 32, 64), pool="max")).stages[0].pool
    x = torch.randn(2, 5, 24, 16)  # [B, S, K, D]
    pooled, _ = stage(x)
    torch.testing.assert_close(pooled, x.amax(dim=2))
    torch.testing.assert_close(stage(x.flip(2))[0], pooled)


def test_ablation_without_lstm_pools_the_last_stage_directly():
    config = PEPNetConfig(name="no-lstm", widths=(16, 32, 64), temporal="none")
    model = PEPNet(config).eval()
    assert model.lstm is None
    assert count_parameters(model) < count_parameters(build("pepnet-tiny"))
    pose, attention = model.forward_with_attention(torch.from_numpy(real_windows(2)))
    assert pose.shape == (2, 6) and attention.shape == (2, 128)


@pytest.mark.parametrize(("key", "value"), [("pool", "avg"), ("temporal", "gru")])
def test_ablation_values_are_checked(key, value):
    with pytest.raises(ValueError, match=f"{key}: must be one of"):
        PEPNetConfig(name="bad", **{key: value})


def test_ablation_t_scale_weighs_time_in_sampling_and_input():
    """t_scale = 4: the network samples and reads (x, y, 4 t); a power of two, so exactly that."""
    points = torch.from_numpy(real_windows(2))
    weighed = PEPNet(PEPNetConfig(name="t4", widths=(16, 32, 64), t_scale=4.0)).eval()
    plain = PEPNet(PEPNetConfig(name="t1", widths=(16, 32, 64))).eval()
    scaled = points * torch.tensor([1.0, 1.0, 4.0])
    for (c, n), (c_want, n_want) in zip(weighed.sample(points), plain.sample(scaled), strict=True):
        assert torch.equal(c, c_want) and torch.equal(n, n_want)
    pairs = zip(weighed.sample(points), plain.sample(points), strict=True)
    assert any(not torch.equal(a[1], b[1]) for a, b in pairs)  # other neighbourhoods than unweighed
    plain.load_state_dict(weighed.state_dict())
    with torch.no_grad():
        torch.testing.assert_close(weighed(points), plain(scaled), rtol=0, atol=0)


def test_ablation_stage_xyz_appends_the_coordinate_offsets_after_stage_one():
    config = PEPNetConfig(name="xyz", widths=(16, 32, 64), stage_xyz=True)
    model = PEPNet(config).eval()
    ins = [s.transfer.linear.in_features if s.transfer is not None else None for s in model.stages]
    assert ins == [6, 2 * 16 + 3, 2 * 32 + 3]  # stage 1 reads the coordinates themselves
    points = torch.from_numpy(real_windows(2))
    centre, neighbours = model.sample(points)[1]  # stage 2: 256 of the 512 stage-1 points
    feats, xyz = torch.randn(2, 512, 16), torch.rand(2, 512, 3)
    with torch.no_grad():
        out = model.stages[1](feats, centre, neighbours, xyz)
        torch.testing.assert_close(model.stages[1](feats, centre, neighbours, xyz + 0.5), out)  # offsets
        assert not torch.allclose(model.stages[1](feats, centre, neighbours, 2 * xyz), out)
        assert torch.isfinite(model(points)).all()
    assert count_parameters(model) > count_parameters(build("pepnet-tiny"))


@pytest.mark.parametrize("value", [0.0, -2.0, 3.0, 0.3])
def test_ablation_t_scale_must_be_a_power_of_two(value):
    with pytest.raises(ValueError, match="t_scale: must be a power of two"):
        PEPNetConfig(name="bad", t_scale=value)


def test_ablation_changes_are_kept_by_the_checkpoint(tmp_path):
    from pepnet.model import networks
    from pepnet.model.checkpoint import LabelStats, load_checkpoint, save_checkpoint

    arch = {"pool": "max", "k": 16, "centroids": [512, 256, 64]}  # as TOML or --arch gives them
    model = networks.create("pepnet-tiny", (240, 180), 1024, arch).eval()
    assert (model.config.pool, model.config.k, model.config.centroids) == ("max", 16, (512, 256, 64))
    stats = LabelStats(mean=[0.0] * 6, std=[1.0] * 6)
    save_checkpoint(tmp_path / "m.pt", networks.to_checkpoint(model, stats, {}))
    again = load_checkpoint(tmp_path / "m.pt").build_model().eval()
    assert again.config == model.config
    pts = torch.from_numpy(real_windows(2))
    with torch.no_grad():
        torch.testing.assert_close(again(pts), model(pts))
    with pytest.raises(ValueError, match=r"arch: unknown keys \['poll'\]"):
        networks.create("pepnet-tiny", (240, 180), 1024, {"poll": "max"})
