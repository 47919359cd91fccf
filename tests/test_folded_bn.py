"""model/folded_bn.py: a widening LinearBN folded into one product is BatchNorm's function and
gradient; which layers fold; training processes keep the memory they free (model/memory.py)."""

from __future__ import annotations

import contextlib
import copy
import subprocess
import sys

import pytest
import torch

from pepnet.model import folded_bn, train_ops
from pepnet.model.pepnet import LinearBN, ResidualBlock

torch.set_num_threads(1)


def step(
    module: torch.nn.Module, x: torch.Tensor, dtype: torch.dtype, fast: bool, **kw
) -> dict[str, torch.Tensor]:
    """One training forward and backward of a copy of `module`: its output, every gradient (x's
    included) and the BatchNorm running statistics after it."""
    m = copy.deepcopy(module).to(dtype).train()
    leaf = x.to(dtype).requires_grad_()
    with contextlib.nullcontext() if fast else train_ops.plain():
        out = m(leaf, **kw)
    out.backward(
        torch.randn(out.shape, generator=torch.Generator().manual_seed(1), dtype=torch.float64).to(dtype)
    )
    found = {"out": out.detach(), "x.grad": leaf.grad}
    found |= {f"{k}.grad": p.grad for k, p in m.named_parameters()}
    return found | {k: b for k, b in m.named_buffers() if b.is_floating_point()}


def features(rows: int, d: int) -> torch.Tensor:
    # post-ReLU features, as the layers see them: non-negative, mean about std
    return torch.relu(torch.randn(rows, d, generator=torch.Generator().manual_seed(0))) + 0.1


CASES = [  # (module, its input width, keyword arguments)
    (lambda: LinearBN(6, 16), 6, {"relu": True}),  # stage 1's transfer layer
    (lambda: LinearBN(8, 16), 8, {"relu": True, "residual": torch.randn(4096, 16)}),
    (lambda: ResidualBlock(16, 0.5), 16, {}),
    (lambda: ResidualBlock(64, 0.5), 64, {}),
]


@pytest.mark.parametrize(("make", "d", "kw"), CASES)
def test_folded_form_is_batchnorms_function_and_gradient_in_float64(make, d: int, kw: dict) -> None:
    torch.manual_seed(0)
    module, x = make(), features(4096, d)
    kw = {k: v.double().requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in kw.items()}
    folded = step(module, x, torch.float64, fast=True, **kw)
    plain = step(module, x, torch.float64, fast=False, **kw)
    assert set(folded) == set(plain)
    for key, exact in plain.items():
        if key.endswith("linear.bias.grad"):  # zero before a BatchNorm: rounding alone, either way
            assert exact.abs().max() < 1e-9 and folded[key].abs().max() < 1e-9, key
            continue
        torch.testing.assert_close(
            folded[key], exact, rtol=1e-9, atol=1e-12 * exact.abs().max().item(), msg=key
        )


@pytest.mark.parametrize(("make", "d", "kw"), CASES)
def test_folded_form_in_float32_is_as_close_to_float64_as_the_plain_form(make, d: int, kw: dict) -> None:
    torch.manual_seed(0)
    module, x = make(), features(20000, d)
    kw = {k: torch.randn(20000, v.shape[1]) if isinstance(v, torch.Tensor) else v for k, v in kw.items()}

    def arguments(dtype: torch.dtype) -> dict:
        return {k: v.to(dtype).requires_grad_() if isinstance(v, torch.Tensor) else v for k, v in kw.items()}

    exact = step(module, x, torch.float64, fast=False, **arguments(torch.float64))

    def error(fast: bool) -> float:
        got = step(module, x, torch.float32, fast, **arguments(torch.float32))
        return max(
            ((got[k].double() - v).abs().max() / v.abs().max()).item()
            for k, v in exact.items()
            if not k.endswith("linear.bias.grad")
        )

    assert error(fast=True) <= 2 * error(fast=False) + 1e-6


def test_only_widening_layers_fold(monkeypatch: pytest.MonkeyPatch) -> None:
    """x^T x costs I^2 products a row: the folded form pays for layers with I < O only, in training
    at fp32 or fp64."""
    folded: list[tuple[int, int]] = []
    original = folded_bn.fold

    def recording(x, weight, *args):  # every folded layer, in a LinearBN or model/residual_block.py
        folded.append((weight.shape[1], weight.shape[0]))
        return original(x, weight, *args)

    monkeypatch.setattr(folded_bn, "fold", recording)
    block = ResidualBlock(32, 0.5).train()
    block(features(256, 32))
    assert folded == [(16, 32)]  # the expand layer, not the reduce
    folded.clear()
    with torch.no_grad():
        block.eval()(features(256, 32))
    assert folded == []  # evaluation keeps BatchNorm's own form
    with torch.autocast("cpu", dtype=torch.bfloat16):
        block.train()(features(256, 32))
    assert folded == []  # and so does bf16 (the variance from x^T x needs fp32's digits)


FAULTS = """
import resource, sys
import torch
from pepnet.model import memory
from pepnet.model.config import VARIANTS
from pepnet.model.pepnet import PEPNet
if sys.argv[1] == "keep":
    assert memory.keep_freed_memory()
torch.set_num_threads(1)
torch.manual_seed(0)
net = PEPNet(VARIANTS["pepnet-tiny"]).train()
x = torch.rand(8, 1024, 3)
x[..., 2] = x[..., 2].sort(dim=1).values
with torch.no_grad():
    samples = net.sample(x)
def step():
    net(x, samples).square().sum().backward()
for _ in range(3):
    step()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    step()
print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) // 3)
"""


def test_training_processes_reuse_freed_memory_instead_of_faulting_it_in() -> None:
    """Page faults per PEPNet-tiny training step (8 windows), after 3 steps: about 10,000 with glibc's
    defaults (each step's tensors on fresh pages), none or a few hundred with the memory kept."""
    counts = {}
    for mode in ("default", "keep"):
        run = subprocess.run([sys.executable, "-c", FAULTS, mode], capture_output=True, text=True, check=True)
        counts[mode] = int(run.stdout)
    assert counts["default"] > 4000 and counts["keep"] < counts["default"] / 10, counts
