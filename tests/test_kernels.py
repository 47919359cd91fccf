"""The fused training kernels (model/kernels.py, kernels.cpp) against the network's plain forms: the
same values and gradients in float64, numerical gradients, any thread count, and the torch forms
where the kernels cannot be built."""

from __future__ import annotations

import logging

import pytest
import torch
from torch.utils import cpp_extension

from pepnet.model import kernels, train_ops
from pepnet.model.config import VARIANTS
from pepnet.model.pepnet import AttentionPool, GeometricAffine, PEPNet

torch.set_num_threads(1)


@pytest.fixture(scope="module", autouse=True)
def built() -> None:
    assert kernels.available(), "the kernels did not build: see the warning logged"


def groups(dtype: torch.dtype, b: int = 3, n: int = 50, s: int = 12, k: int = 8, c: int = 5):
    """Features and sampling indices as a stage sees them: each centroid one of its own neighbours,
    points shared between groups, one sample far from zero mean."""
    g = torch.Generator().manual_seed(0)
    feats = torch.randn(b, n, c, generator=g, dtype=dtype)
    feats[-1] = 3 * feats[-1] + 5
    centres = torch.stack([torch.randperm(n, generator=g)[:s] for _ in range(b)])
    neighbours = torch.randint(0, n, (b, s, k), generator=g)
    neighbours[..., 0] = centres
    return feats, centres, neighbours


def affine_module(c: int, dtype: torch.dtype) -> GeometricAffine:
    affine = GeometricAffine(c).to(dtype)
    with torch.no_grad():
        affine.alpha.uniform_(0.5, 1.5, generator=torch.Generator().manual_seed(1))
        affine.beta.normal_(generator=torch.Generator().manual_seed(2))
    return affine.eval()  # the plain form


def outputs_and_grads(f, leaves: list[torch.Tensor]) -> list[torch.Tensor]:
    outs = f()
    outs = outs if isinstance(outs, tuple) else (outs,)
    g = torch.Generator().manual_seed(3)
    loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in outs)
    return [o.detach() for o in outs] + list(torch.autograd.grad(loss, leaves))


# the loops take the network's channel counts as constants (16) and any other at run time (5)
@pytest.mark.parametrize("c", [5, 16])
def test_group_affine_is_the_plain_grouping_in_float64(c: int) -> None:
    feats, centres, neighbours = groups(torch.float64, c=c)
    feats.requires_grad_()
    affine = affine_module(feats.shape[-1], torch.float64)
    leaves = [feats, affine.alpha, affine.beta]
    fused = outputs_and_grads(
        lambda: kernels.group_affine(feats, centres, neighbours, affine.alpha, affine.beta, affine.EPS),
        leaves,
    )
    plain = outputs_and_grads(lambda: affine(feats, centres, neighbours), leaves)
    assert fused[0].shape == (3, 12, 8, 2 * c)
    for mine, theirs in zip(fused, plain, strict=True):
        assert (mine - theirs).abs().max() <= 1e-12 * theirs.abs().max()


def test_attention_pool_is_the_plain_pooling_in_float64() -> None:
    # a stage's groups (at a width taken at run time and at a constant one), the temporal pooling's
    for shape in [(3, 12, 8, 5), (3, 12, 8, 16), (2, 128, 64)]:
        x = torch.randn(shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
        x.requires_grad_()
        pool = AttentionPool(shape[-1]).double().eval()
        leaves = [x, pool.score.weight, pool.score.bias]
        # both outputs carry a gradient: the pooled vector and the weights (which the API returns)
        fused = outputs_and_grads(lambda: kernels.attention_pool(x, pool.score), leaves)  # noqa: B023
        plain = outputs_and_grads(lambda: pool(x), leaves)  # noqa: B023
        for mine, theirs in zip(fused, plain, strict=True):
            assert mine.shape == theirs.shape
            # the score's bias has no gradient (a softmax ignores a common shift): 0 up to rounding
            assert (mine - theirs).abs().max() <= 1e-12 * theirs.abs().max().clamp_min(1)


@pytest.mark.parametrize("c", [5, 16])
def test_relu_grad_sums_is_the_masked_gradient_and_its_column_sums(c: int) -> None:
    g = torch.Generator().manual_seed(0)
    grad, out = (torch.randn(300, c, generator=g, dtype=torch.float64) for _ in range(2))
    dz, sums = kernels.relu_grad_sums(grad, out)
    assert torch.equal(dz, torch.where(out > 0, grad, 0.0))
    assert (sums - dz.sum(0)).abs().max() <= 1e-12 * dz.abs().sum(0).max()
    same, sums = kernels.relu_grad_sums(grad)  # no ReLU: the gradient itself, not a copy
    assert same.data_ptr() == grad.data_ptr() and (sums - grad.sum(0)).abs().max() <= 1e-12 * grad.abs().sum()
    with pytest.raises(RuntimeError, match=r"out: must be grad's shape \[300, 5\]"):
        torch.ops.pepnet.relu_grad_sums(torch.randn(300, 5, dtype=torch.float64), out[:, :3].contiguous())


def test_the_gradients_are_the_numerical_ones() -> None:
    feats, centres, neighbours = groups(torch.float64, b=2, n=12, s=4, k=3, c=3)
    alpha, beta = torch.rand(3, dtype=torch.float64) + 0.5, torch.randn(3, dtype=torch.float64)
    leaves = tuple(t.requires_grad_() for t in (feats, alpha, beta))
    assert torch.autograd.gradcheck(
        lambda f, a, b: kernels.group_affine(f, centres, neighbours, a, b, 1e-5), leaves
    )
    x = torch.randn(4, 6, 3, dtype=torch.float64, requires_grad=True)
    score = torch.nn.Linear(3, 1).double()
    assert torch.autograd.gradcheck(
        lambda x, w, b: kernels._AttentionPool.apply(x, w, b, True), (x, score.weight, score.bias)
    )


def test_float32_is_as_close_as_the_plain_form() -> None:
    feats, centres, neighbours = groups(torch.float64, b=4, n=512, s=256, k=24, c=32)
    affine = affine_module(32, torch.float64)
    exact = affine(feats, centres, neighbours)
    affine32 = affine_module(32, torch.float32)
    f32 = feats.float()
    fused = kernels.group_affine(f32, centres, neighbours, affine32.alpha, affine32.beta, affine32.EPS)
    plain = affine32(f32, centres, neighbours)
    err = lambda t: ((t.double() - exact).abs().max() / exact.abs().max()).item()  # noqa: E731
    assert err(fused) <= max(2 * err(plain), 1e-6)


def test_the_results_do_not_depend_on_the_thread_count() -> None:
    feats, centres, neighbours = groups(torch.float32, b=5, n=256, s=64, k=16, c=16)
    feats.requires_grad_()
    affine = affine_module(16, torch.float32)
    pool = AttentionPool(32)
    leaves = [feats, affine.alpha, affine.beta, pool.score.weight, pool.score.bias]

    def run() -> list[torch.Tensor]:
        return outputs_and_grads(
            lambda: kernels.attention_pool(
                kernels.group_affine(feats, centres, neighbours, affine.alpha, affine.beta, affine.EPS),
                pool.score,
            ),
            leaves,
        )

    one = run()
    torch.set_num_threads(2)
    try:
        two = run()
    finally:
        torch.set_num_threads(1)
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


def test_the_network_trains_with_them_and_evaluates_without(monkeypatch) -> None:
    net = PEPNet(VARIANTS["pepnet-tiny"]).train()
    calls: list[str] = []
    for name in ("group_affine", "attention_pool"):
        f = getattr(kernels, name)
        monkeypatch.setattr(kernels, name, lambda *a, f=f, name=name: calls.append(name) or f(*a))
    points = torch.rand(2, 1024, 3).sort(dim=1).values
    net(points).sum().backward()
    # every stage groups and pools with them, and the temporal pooling too
    assert calls.count("group_affine") == 3 and calls.count("attention_pool") == 4
    calls.clear()
    with train_ops.plain():  # the benchmark's baseline step
        net(points)
    with torch.no_grad():
        net.eval()(points)
    assert calls == []
    assert not kernels.takes(torch.zeros(1, dtype=torch.float16))  # torch's forms serve the rest


def test_without_a_compiler_training_keeps_the_torch_forms(monkeypatch, caplog) -> None:
    def fail(*args, **kwargs):
        raise RuntimeError("Error building extension 'pepnet_kernels': no compiler")

    kernels.available.cache_clear()
    monkeypatch.setattr(cpp_extension, "load", fail)
    try:
        with caplog.at_level(logging.WARNING, logger="pepnet.model.kernels"):
            assert not kernels.available()
            assert not kernels.takes(torch.zeros(1))
        assert "could not be built" in caplog.text and "no compiler" in caplog.text
        torch.manual_seed(0)
        net = PEPNet(VARIANTS["pepnet-tiny"]).train()
        loss = net(torch.rand(2, 1024, 3).sort(dim=1).values).square().sum()
        loss.backward()
        assert torch.isfinite(loss) and all(p.grad is not None for p in net.stages.parameters())
    finally:
        monkeypatch.undo()
        kernels.available.cache_clear()
        assert kernels.available()


def test_inputs_they_cannot_take_are_errors_that_name_the_field() -> None:
    feats, centres, neighbours = groups(torch.float32)
    alpha, beta = torch.ones(5), torch.zeros(5)
    bad = neighbours.clone()
    bad[1, 2, 3] = feats.shape[1]  # one past the last point: the loop would read outside feats
    with pytest.raises(RuntimeError, match="neighbours, centres: must index feats' 50 points"):
        kernels.group_affine(feats, centres, bad, alpha, beta, 1e-5)
    with pytest.raises(RuntimeError, match="alpha: must hold 5 contiguous numbers"):
        kernels.group_affine(feats, centres, neighbours, torch.ones(4), beta, 1e-5)
    pool = AttentionPool(6)
    with pytest.raises(RuntimeError, match="weight: must hold 5 contiguous numbers"):
        kernels.attention_pool(torch.zeros(2, 3, 5), pool.score)
    y = torch.zeros(10, 4)
    with pytest.raises(RuntimeError, match="shift: must hold 4 contiguous numbers of Float"):
        torch.ops.pepnet.bn_relu(y, torch.ones(4), torch.zeros(4, dtype=torch.float64))
