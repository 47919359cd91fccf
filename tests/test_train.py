"""Training end to end on a tiny simulated sequence: checkpoints, label statistics, resume, config, CLI."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from train_support import tiny_sequence
from typer.testing import CliRunner

from pepnet.cli import app
from pepnet.model.baseline import PoseCNN
from pepnet.model.checkpoint import load_checkpoint
from pepnet.model.evaluate import predict
from pepnet.model.loss import PoseLoss
from pepnet.model.train import (
    TrainConfig,
    prepare_sequences,
    resume_config,
    targets,
    train,
    window_dataset,
)

SMALL = {"max_windows": 48, "batch_size": 8, "threads": 1}


def test_splits_keep_test_windows_out_of_training_and_validation() -> None:
    for split in ("random", "novel"):
        (s,) = prepare_sequences(TrainConfig(sequences=[str(tiny_sequence())], split=split, max_windows=60))
        train_, val, test = set(s.train.tolist()), set(s.val.tolist()), set(s.test.tolist())
        assert not train_ & test and not val & test and not train_ & val
        assert train_ | val | test == set(range(len(s.bounds))) and len(s.bounds) == 60
        assert len(test) == 18 and len(val) >= 1
        if split == "novel":
            assert min(test) > max(train_ | val)  # the last 30% in time


def test_two_epochs_through_the_cli_write_loadable_checkpoints_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "run"
    config = tmp_path / "train.toml"
    config.write_text(f'model = "pepnet-tiny"\nepochs = 2\nbatch_size = 8\nmax_windows = 48\nout = "{out}"\n')
    result = CliRunner().invoke(
        app, ["train", str(tiny_sequence()), "--config", str(config), "--threads", "1"]
    )
    assert result.exit_code == 0, result.output

    ckpt = load_checkpoint(out / "last.pt")  # weights_only=True inside
    assert ckpt.extra["epoch"] == 2 and len(ckpt.extra["history"]) == 2
    assert (out / "best.pt").is_file() and (out / "history.json").is_file()
    assert ckpt.extra["train_config"]["epochs"] == 2 and ckpt.config.name == "pepnet-tiny"
    # the label statistics are those of the training windows
    (s,) = prepare_sequences(TrainConfig(sequences=[str(tiny_sequence())], max_windows=48))
    y = targets(s.labels)[s.train]
    np.testing.assert_allclose(ckpt.label_stats.mean, y.mean(axis=0), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ckpt.label_stats.std, np.maximum(y.std(axis=0), 1e-6), rtol=1e-6, atol=1e-9)
    assert ckpt.data_summary["sequences"][0]["train"] == len(s.train)

    # resume for one more epoch: the run continues at epoch 3 with its history
    result = CliRunner().invoke(app, ["train", "--resume", str(out / "last.pt"), "--epochs", "3"])
    assert result.exit_code == 0, result.output
    again = load_checkpoint(out / "last.pt")
    assert again.extra["epoch"] == 3
    assert again.extra["history"][:2] == ckpt.extra["history"]
    assert any(not torch.equal(again.state_dict[k], ckpt.state_dict[k]) for k in ckpt.state_dict)


def test_resumed_training_equals_uninterrupted_training(tmp_path: Path) -> None:
    seq = [str(tiny_sequence())]
    whole = train(TrainConfig(sequences=seq, out=str(tmp_path / "a"), model="baseline", epochs=2, **SMALL))
    train(TrainConfig(sequences=seq, out=str(tmp_path / "b"), model="baseline", epochs=1, **SMALL))
    resumed = train(resume_config(tmp_path / "b" / "last.pt", epochs=2))
    for k, v in whole.state_dict().items():
        torch.testing.assert_close(resumed.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_init_seed_changes_the_run_but_not_the_split(tmp_path: Path) -> None:
    """Run-to-run spread is measured on the same test windows: init_seed moves weights, not windows."""
    seq = [str(tiny_sequence())]

    def run(name: str, init_seed: int | None) -> torch.nn.Module:
        cfg = TrainConfig(sequences=seq, out=str(tmp_path / name), model="baseline", epochs=1, **SMALL)
        return train(TrainConfig(**{**cfg.__dict__, "init_seed": init_seed}))

    default, other, again = run("a", None), run("b", 1), run("c", 1)
    summaries = [load_checkpoint(tmp_path / n / "last.pt").data_summary for n in "abc"]
    assert summaries[0] == summaries[1] == summaries[2]  # the same split and test windows
    moved = [
        k
        for k, v in default.state_dict().items()
        if v.is_floating_point() and not torch.equal(v, other.state_dict()[k])
    ]
    assert moved  # other initial weights
    for k, v in other.state_dict().items():
        torch.testing.assert_close(again.state_dict()[k], v, rtol=0, atol=0, msg=k)


def test_jitter_augments_the_training_points_reproducibly(tmp_path: Path) -> None:
    seq = [str(tiny_sequence())]

    def run(name: str, jitter: float) -> list[dict]:
        train(TrainConfig(sequences=seq, out=str(tmp_path / name), epochs=1, jitter=jitter, **SMALL))
        return load_checkpoint(tmp_path / name / "last.pt").extra["history"]

    plain, noisy, again = run("a", 0.0), run("b", 0.01), run("c", 0.01)
    assert noisy[0]["train_loss"] != plain[0]["train_loss"]  # other inputs, same weights and batches
    assert again[0]["train_loss"] == noisy[0]["train_loss"]  # the noise is seeded
    with pytest.raises(ValueError, match="jitter: must be >= 0"):
        TrainConfig(jitter=-0.01)
    with pytest.raises(ValueError, match="jitter: applies to the point networks only"):
        TrainConfig(model="baseline", jitter=0.01)


def test_baseline_fits_its_training_windows(tmp_path: Path) -> None:
    cfg = TrainConfig(sequences=[str(tiny_sequence())], out=str(tmp_path / "b"), model="baseline", epochs=12,
                      lr=3e-3, **SMALL)  # fmt: skip
    network = train(cfg)
    assert isinstance(network, PoseCNN)
    ckpt = load_checkpoint(tmp_path / "b" / "last.pt")
    history = ckpt.extra["history"]
    assert history[-1]["train_loss"] < 0.75 * history[0]["train_loss"]
    # in eval mode, on its training windows, it beats predicting the training mean
    (s,) = prepare_sequences(cfg)
    pred, idx = predict(
        network, window_dataset(network, s, "train", training=False, seed=0), ckpt.label_stats
    )
    mean, std = np.array(ckpt.label_stats.mean), np.array(ckpt.label_stats.std)
    truth = torch.from_numpy((targets(s.labels)[idx] - mean) / std)
    fitted = PoseLoss()(torch.from_numpy((pred - mean) / std), truth).item()
    trivial = PoseLoss()(torch.zeros_like(truth), truth).item()
    assert fitted < 0.85 * trivial, (fitted, trivial)


def test_config_file_errors_and_flag_precedence(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text('epochs = 5\nsplit = "novel"\nbogus = 1\n')
    with pytest.raises(ValueError, match=r"unknown keys \['bogus'\]"):
        TrainConfig.from_toml(path)
    path.write_text('epochs = 5\nsplit = "novel"\n')
    cfg = TrainConfig.from_toml(path, epochs=7, split=None)
    assert cfg.epochs == 7 and cfg.split == "novel"
    with pytest.raises(ValueError, match="model: must be one of"):
        TrainConfig(model="resnet")
    with pytest.raises(ValueError, match="split: must be one of"):
        TrainConfig(split="temporal")


def test_cli_names_bad_input_instead_of_crashing(tmp_path: Path) -> None:
    def error(*args: str) -> str:
        result = CliRunner().invoke(app, list(args))
        assert result.exit_code == 2, result.output  # a usage error, not a traceback
        return " ".join(result.output.replace("│", " ").split())  # unwrap the error box

    assert "not a sequence folder or zip file" in error("train", str(tmp_path / "missing"), "--epochs", "1")
    assert "no such file" in error("evaluate", str(tmp_path / "missing.pt"))
    assert "no such file" in error("train", "--resume", str(tmp_path / "missing.pt"))
