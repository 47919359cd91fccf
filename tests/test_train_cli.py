"""`pepnet train`'s flags come from TrainConfig: every field is a flag showing the field's default,
and what the command line gives reaches the config over a TOML file's values."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

from pepnet.cli import app
from pepnet.model.train_config import TrainConfig

# A value other than the default for every field, and its flags.
CHANGED: dict[str, tuple[object, list[str]]] = {
    "sequences": (["a", "b"], ["a", "b"]),
    "out": ("runs/x", ["--out", "runs/x"]),
    "model": ("pepnet", ["--model", "pepnet"]),
    "split": ("novel", ["--split", "novel"]),
    "windows": ("stream", ["--windows", "stream"]),
    "sampling": ("random", ["--sampling", "random"]),
    "loss": ("mse", ["--loss", "mse"]),
    "amp": (True, ["--amp"]),
    "arch": ({"pool": "max", "widths": [8, 16, 32]}, ["--arch", "pool=max", "--arch", "widths=[8, 16, 32]"]),
    "jitter": (0.01, ["--jitter", "0.01"]),
    "test_fraction": (0.2, ["--test-fraction", "0.2"]),
    "val_fraction": (0.25, ["--val-fraction", "0.25"]),
    "max_windows": (48, ["--max-windows", "48"]),
    "num_points": (512, ["--num-points", "512"]),
    "epochs": (3, ["--epochs", "3"]),
    "batch_size": (8, ["--batch-size", "8"]),
    "lr": (0.003, ["--lr", "0.003"]),
    "weight_decay": (0.0, ["--weight-decay", "0"]),
    "alpha": (1.0, ["--alpha", "1"]),
    "beta": (2.0, ["--beta", "2"]),
    "seed": (4, ["--seed", "4"]),
    "init_seed": (5, ["--init-seed", "5"]),
    "num_workers": (1, ["--num-workers", "1"]),
    "threads": (1, ["--threads", "1"]),
    "processes": (2, ["--processes", "2"]),
    "sync_batchnorm": (False, ["--no-sync-batchnorm"]),
    "device": ("cpu", ["--device", "cpu"]),
    "resume": ("runs/x/last.pt", ["--resume", "runs/x/last.pt"]),
}


@pytest.fixture
def configs(monkeypatch: pytest.MonkeyPatch) -> list[TrainConfig]:
    """The configs `pepnet train` would train, in place of training."""
    import pepnet.model.train

    seen: list[TrainConfig] = []
    monkeypatch.setattr(pepnet.model.train, "train", seen.append)
    return seen


def invoke(*args: str) -> None:
    result = CliRunner().invoke(app, ["train", *args])
    assert result.exit_code == 0, result.output


def test_every_setting_is_a_flag_that_shows_the_dataclass_default() -> None:
    command = typer.main.get_command(app).commands["train"]  # type: ignore[attr-defined]
    params = {p.name: p for p in command.params}
    assert set(params) - {"config", "help"} == {f.name for f in dataclasses.fields(TrainConfig)}
    assert params["sequences"].param_type_name == "argument"
    for f in dataclasses.fields(TrainConfig):
        param = params[f.name]
        assert param.default is None  # unset flags leave the file's or checkpoint's value alone
        if f.name != "sequences":
            assert param.help.startswith(f.metadata["help"].removesuffix(".")), f.name
        if f.default not in (None, dataclasses.MISSING):
            shown = json.dumps(f.default) if isinstance(f.default, bool) else f.default
            assert f"(default: {shown})" in param.help, f.name


def test_the_dataclass_defaults_are_the_commands(configs: list[TrainConfig]) -> None:
    invoke("seq")
    assert configs == [TrainConfig(sequences=["seq"])]


def test_every_flag_reaches_the_config_over_the_file(tmp_path: Path, configs: list[TrainConfig]) -> None:
    assert set(CHANGED) == {f.name for f in dataclasses.fields(TrainConfig)}  # a new field needs a row
    path = tmp_path / "train.toml"
    path.write_text('sequences = ["c"]\nepochs = 9\narch = {pool = "attention"}\nlr = 0.5\n')
    invoke("--config", str(path), *(arg for _, args in CHANGED.values() for arg in args))
    assert configs == [TrainConfig(**{name: value for name, (value, _) in CHANGED.items()})]

    # flags left out keep the file's values, and --no-amp turns off a file's amp
    path.write_text('epochs = 9\nsplit = "novel"\namp = true\n')
    invoke("--config", str(path), "--epochs", "2", "--no-amp")
    assert configs[1] == TrainConfig(epochs=2, split="novel", amp=False)


def test_the_documented_config_file_loads(tmp_path: Path) -> None:
    text = (Path(__file__).parent.parent / "docs" / "TRAINING.md").read_text()
    path = tmp_path / "train.toml"
    path.write_text(text.split("```toml\n", 1)[1].split("```", 1)[0])
    cfg = TrainConfig.from_toml(path)
    assert cfg.arch == {"pool": "max"} and cfg.split == "novel" and len(cfg.sequences) == 2


def test_a_bad_flag_value_names_the_setting_and_the_rule() -> None:
    def error(*args: str) -> str:
        result = CliRunner().invoke(app, ["train", *args])
        assert result.exit_code == 2, result.output  # a usage error, not a traceback
        return " ".join(result.output.replace("│", " ").split())

    assert "arch: must be KEY=VALUE, got 'pool'" in error("seq", "--arch", "pool")
    assert "device: must be one of ['auto', 'cpu', 'cuda'], got 'mps'" in error("seq", "--device", "mps")
    assert "Invalid value for '--epochs'" in error("seq", "--epochs", "many")


def test_the_flags_are_built_without_torch() -> None:
    """`pepnet serve` and `pepnet --help` must not load torch, and the train flags are built at import."""
    code = "import sys; sys.modules['torch'] = None\nfrom pepnet.cli import app\napp(['train', '--help'])"
    env = {**os.environ, "COLUMNS": "200"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    assert out.returncode == 0, out.stderr
    assert "--init-seed" in out.stdout and "(default: 30)" in out.stdout
