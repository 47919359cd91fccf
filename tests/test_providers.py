"""The server's onnxruntime execution providers as a setting (PEPNET_PROVIDERS): the CPU by default; a
provider this onnxruntime build lacks is refused before any port opens, naming the setting. The CUDA
case runs where onnxruntime-gpu and a GPU are (docs/GPU.md): there the session must have started the
CUDA provider, which onnxruntime would otherwise drop with a warning only."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from pepnet import BUNDLED_MODEL
from pepnet.cli import app
from pepnet.server.model import PoseModel, inspect
from pepnet.server.settings import ServerSettings

CPU, CUDA = "CPUExecutionProvider", "CUDAExecutionProvider"


def windows(model: PoseModel, count: int = 4) -> np.ndarray:
    rng = np.random.default_rng(0)
    md, n = model.metadata, model.num_points
    xy = rng.random((count, n, 2)) * (md.sensor_width - 1, md.sensor_height - 1)
    t = np.sort(rng.integers(0, 30_000, (count, n, 1)), axis=1)
    return np.concatenate([xy, t - t[:, :1]], axis=2).astype(np.float32)


def test_the_default_is_the_cpu_provider():
    settings = ServerSettings()
    assert settings.providers == (CPU,)
    model = PoseModel(BUNDLED_MODEL, inspect(BUNDLED_MODEL)[0], 1, 1, settings.providers)
    assert model.session.get_providers() == [CPU]


def test_the_environment_names_providers_comma_separated(monkeypatch):
    available = [p for p in ort.get_available_providers() if p != CPU]
    names = [*available[:1], CPU]
    monkeypatch.setenv("PEPNET_PROVIDERS", " , ".join(names))
    assert ServerSettings().providers == tuple(names)


@pytest.mark.parametrize("name", ["NoSuchExecutionProvider", CUDA])
def test_a_provider_this_build_lacks_is_refused_naming_the_setting(monkeypatch, name):
    if name in ort.get_available_providers():
        pytest.skip(f"this onnxruntime build has {name}")
    monkeypatch.setenv("PEPNET_PROVIDERS", f"{name},{CPU}")
    with pytest.raises(ValidationError) as err:
        ServerSettings()
    (error,) = err.value.errors()
    assert error["loc"] == ("providers",)
    assert f"got {name!r} at index 0" in error["msg"] and "onnxruntime-gpu" in error["msg"]
    assert CPU in error["msg"]  # what the build has


def test_pepnet_serve_stops_before_listening_on_a_provider_it_lacks():
    if CUDA in ort.get_available_providers():
        pytest.skip("this onnxruntime build has the CUDA provider")
    for flags, env in (([], {"PEPNET_PROVIDERS": CUDA}), (["--providers", f"{CUDA},{CPU}"], {})):
        result = CliRunner().invoke(app, ["serve", *flags], env=env)
        assert result.exit_code == 2, result.output
        text = " ".join(result.output.split())  # as the console wrapped it
        assert "providers: must be providers this onnxruntime build has" in text
        assert f"got '{CUDA}' at index 0 (flag --providers or PEPNET_PROVIDERS)" in text


@pytest.mark.skipif(CUDA not in ort.get_available_providers(), reason="needs onnxruntime-gpu and a GPU")
def test_the_cuda_provider_serves_the_cpus_poses():
    metadata = inspect(BUNDLED_MODEL)[0]
    gpu = PoseModel(BUNDLED_MODEL, metadata, providers=(CUDA, CPU))
    cpu = PoseModel(BUNDLED_MODEL, metadata)
    assert gpu.session.get_providers()[0] == CUDA
    events = windows(cpu)
    a, b = gpu.run(events), cpu.run(events)
    np.testing.assert_allclose(a.translation, b.translation, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(a.euler, b.euler, rtol=1e-4, atol=1e-5)
