"""bench/device_check.py's pure parts: the epoch plan, pytest's summary line, the ratios and their
spread. (The script itself is rehearsed with --toy; docs/GPU.md.)"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parent.parent / "bench" / "device_check.py"
spec = importlib.util.spec_from_file_location("device_check", SCRIPT)
assert spec and spec.loader
dc = sys.modules["device_check"] = importlib.util.module_from_spec(spec)  # dataclasses look it up
spec.loader.exec_module(dc)

SECONDS = {"pepnet-tiny": 1.0, "baseline": 0.5, "pepnet": 4.0}


def test_equal_epochs_for_all_when_the_floor_fits():
    # 1 + floor(1100 / 5.5) = 201 epochs each
    assert dc.plan_epochs(SECONDS, 1100.0) == dict.fromkeys(SECONDS, 201)


def test_the_floored_variants_get_the_floor_and_full_pepnet_the_rest():
    # everyone: 1 + floor(300 / 5.5) = 55 < 100; the floor costs 99 * 1.5 = 148.5 s, leaving 151.5 s
    # for full PEPNet: 1 + floor(151.5 / 4) = 38 epochs
    assert dc.plan_epochs(SECONDS, 300.0) == {"pepnet-tiny": 100, "baseline": 100, "pepnet": 38}


def test_equal_epochs_when_the_floor_leaves_full_pepnet_less_than_two():
    # the floor costs 148.5 s of 150: full PEPNet would get 1 epoch, so all get 1 + floor(150 / 5.5)
    assert dc.plan_epochs(SECONDS, 150.0) == dict.fromkeys(SECONDS, 28)


def test_seeds_share_the_budget_and_the_cap_holds():
    assert dc.plan_epochs(SECONDS, 1100.0, runs_per_variant=2) == dict.fromkeys(SECONDS, 101)
    assert dc.plan_epochs(SECONDS, 1e9, cap=1000) == dict.fromkeys(SECONDS, 1000)
    assert dc.plan_epochs(SECONDS, -5.0) == dict.fromkeys(SECONDS, 1)  # out of time: the first epoch only


def test_an_epoch_of_no_time_is_refused():
    with pytest.raises(ValueError, match="epoch_s: every epoch takes some time"):
        dc.plan_epochs({"pepnet": 0.0}, 100.0)


def test_pytest_summary_counts():
    text = "...\n===== 6 passed, 2 skipped, 1 warning in 12.3s =====\n"
    assert dc.test_counts(text) == {"passed": 6, "skipped": 2, "warning": 1}
    assert dc.test_counts("") == {}


def medians(m: float, deg: float) -> dict:
    return {"median_translation_m": m, "median_rotation_deg": deg}


def test_ratios_per_part_and_seed_with_their_range():
    scores = {
        ("baseline", 0): {"parts": {"a": medians(0.02, 2.0), "b": medians(0.04, 4.0)}},
        ("pepnet", 0): {"parts": {"a": medians(0.01, 3.0), "b": medians(0.06, 4.0)}},
        ("baseline", 1): {"parts": {"a": medians(0.02, 2.0), "b": medians(0.04, 0.0)}},  # no rotation on b
        ("pepnet", 1): {"parts": {"a": medians(0.03, 1.0), "b": medians(0.04, 1.0)}},
    }
    r = dc.ratios(scores, ["pepnet", "baseline"])
    assert r["pepnet"]["tx"] == {"median": 1.25, "min": 0.5, "max": 1.5, "n": 4}  # 0.5, 1.5, 1.5, 1.0
    assert r["pepnet"]["rx"] == {"median": 1.0, "min": 0.5, "max": 1.5, "n": 3}  # 1.5, 1.0, 0.5
    assert r["baseline"]["tx"]["median"] == 1.0


@pytest.mark.slow
def test_training_resumes_onto_the_planned_epochs_and_stops_at_the_deadline(tmp_path):
    from train_support import tiny_sequence

    from pepnet.model.train import TrainConfig

    cfg = TrainConfig(
        sequences=[str(tiny_sequence())], out=str(tmp_path / "run"), model="baseline", max_windows=48,
        batch_size=8, epochs=1,
    )  # fmt: skip
    first = dc.train_epochs(cfg, "cpu", float("inf"), tmp_path / "log")
    assert [h["epoch"] for h in first["history"]] == [1] and len(first["epoch_s"]) == 1
    longer = dc.replace(cfg, epochs=3, resume=str(tmp_path / "run" / "last.pt"))
    late = dc.train_epochs(longer, "cpu", 0.0, tmp_path / "log")  # the deadline has passed
    assert [h["epoch"] for h in late["history"]] == [1] and late["epoch_s"] == []
    done = dc.train_epochs(longer, "cpu", float("inf"), tmp_path / "log")
    assert [h["epoch"] for h in done["history"]] == [1, 2, 3]
    assert "deadline: stopped before epoch 2 of 3" in (tmp_path / "log").read_text()
