"""Window labels against an analytic trajectory, the label cache, the splits and the Dataset."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from support import load_ijrr_slice

from pepnet.events import cut_windows, window_points
from pepnet.model.data import windows
from pepnet.model.data.dataset import WindowDataset
from pepnet.model.data.splits import carve_validation, novel_split, random_split
from pepnet.model.data.types import Events, Sequence, Trajectory
from pepnet.model.data.windows import cut, make_windows, pose_windows

OMEGA = np.array([0.0, 0.0, 2.5])  # rad/s about z: passes pi, so the Euler angle must be unwrapped
VELOCITY = np.array([0.3, -0.1, 0.05])  # m/s
ORIGIN = np.array([1.0, 2.0, 3.0])


def analytic_sequence(tmp_path=None, n_events=40_000, seconds=2.0) -> Sequence:
    """Real event positions on a synthetic clock; pose: constant velocity, constant rotation rate."""
    ev = load_ijrr_slice("poster_rotation")
    rng = np.random.default_rng(0)
    k = rng.integers(0, len(ev["x"]), n_events)
    t = np.sort(rng.integers(0, int(seconds * 1e6), n_events))
    gt_t = np.arange(0, int(seconds * 1e6) + 5000, 5000)  # 200 Hz
    traj = Trajectory(
        gt_t,
        np.outer(gt_t / 1e6, VELOCITY) + ORIGIN,
        (Rotation.from_rotvec(np.outer(gt_t / 1e6, OMEGA)) * Rotation.from_euler("x", 0.2)).as_quat(),
    )
    return Sequence(
        name="analytic",
        events=Events(t, ev["x"][k], ev["y"][k], ev["p"][k]),
        trajectory=traj,
        calib=None,
        cache_key=None if tmp_path is None else "analytic-v1",
        cache_dir=tmp_path,
    )


def test_labels_are_the_pose_at_each_windows_last_event():
    seq = analytic_sequence()
    bounds, labels = make_windows(seq, 1024)
    assert np.array_equal(bounds, cut_windows(len(seq.events), 1024))
    assert len(labels) == len(bounds) == 40_000 // 1025
    t_end = seq.events.t[bounds[:, 1] - 1]
    assert np.array_equal(labels.t_end, t_end)
    s = t_end / 1e6
    assert np.allclose(labels.translation, np.outer(s, VELOCITY) + ORIGIN, atol=1e-12)
    truth = Rotation.from_rotvec(np.outer(s, OMEGA)) * Rotation.from_euler("x", 0.2)
    assert np.allclose((Rotation.from_quat(labels.quaternion) * truth.inv()).magnitude(), 0, atol=1e-9)
    # Unwrapped Euler z grows steadily past pi (2.5 rad/s over 2 s reaches 5 rad); no 2 pi jumps.
    assert labels.euler[-1, 2] > 4.5 and np.all(np.diff(labels.euler[:, 2]) > 0)
    assert np.allclose(labels.euler[:, 2], 2.5 * s, atol=1e-9)
    back = Rotation.from_euler("xyz", labels.euler)  # the Euler targets describe the same rotations
    assert np.allclose((back * truth.inv()).magnitude(), 0, atol=1e-9)
    assert np.all(np.sum(labels.quaternion[1:] * labels.quaternion[:-1], axis=1) > 0)  # continuous sign
    assert labels.valid.all()
    assert labels.targets.shape == (len(bounds), 6) and labels.targets.dtype == np.float32


def test_labels_outside_the_ground_truth_are_flagged():
    seq = analytic_sequence()
    seq.trajectory = Trajectory(
        *(a[20:] for a in (seq.trajectory.t, seq.trajectory.position, seq.trajectory.quaternion))
    )
    _, labels = make_windows(seq, 1024)
    early = labels.t_end < seq.trajectory.t[0]
    assert early.any() and np.array_equal(labels.valid, ~early)
    assert np.allclose(labels.translation[early], seq.trajectory.position[0])


def test_label_cache_is_keyed_by_sequence_and_n(tmp_path, monkeypatch):
    seq = analytic_sequence(tmp_path)
    _, first = make_windows(seq, 512)
    assert len(list(tmp_path.glob("labels-n512-*.npz.cache"))) == 1
    monkeypatch.setattr(
        windows, "_interpolate", lambda *a: (_ for _ in ()).throw(AssertionError("recomputed"))
    )
    _, again = make_windows(seq, 512)
    assert np.array_equal(first.euler, again.euler) and np.array_equal(first.valid, again.valid)
    seq.cache_key = "analytic-v2"  # the data changed: the cache must not be used
    with pytest.raises(AssertionError, match="recomputed"):
        make_windows(seq, 512)


def test_pose_windows_end_at_each_pose():
    seq = analytic_sequence()
    n = 256
    bounds = pose_windows(seq, n)
    assert np.all(bounds[:, 1] - bounds[:, 0] == n + 1)
    last_t = seq.events.t[bounds[:, 1] - 1]
    poses = seq.trajectory.t[np.searchsorted(seq.trajectory.t, last_t)]  # the pose each window is for
    assert np.all(last_t <= poses)
    # the window's last event is the last one at or before its pose: the next event comes after it
    after = bounds[:, 1] < len(seq.events)
    assert np.all(seq.events.t[bounds[after, 1]] > poses[after])
    assert len(np.unique(bounds[:, 1])) == len(bounds)  # one window per distinct last event
    # every pose with enough events before it (and a new event since the previous pose) has one
    stops = np.searchsorted(seq.events.t, seq.trajectory.t, side="right")
    assert len(bounds) == len(np.unique(stops[stops >= n + 1]))
    assert np.array_equal(cut(seq, n, "pose"), bounds)
    assert np.array_equal(cut(seq, n, "stream"), cut_windows(len(seq.events), n))
    with pytest.raises(ValueError, match="windows: must be one of"):
        cut(seq, n, "frames")


def test_splits():
    train, test = random_split(1000, seed=1)
    assert len(test) == 300 and len(train) == 700
    assert np.array_equal(np.sort(np.concatenate([train, test])), np.arange(1000))
    again, _ = random_split(1000, seed=1)
    other, _ = random_split(1000, seed=2)
    assert np.array_equal(train, again) and not np.array_equal(train, other)
    assert test.max() > 900 and test.min() < 100  # spread over the sequence, not a block

    train, test = novel_split(1000)
    assert np.array_equal(train, np.arange(700)) and np.array_equal(test, np.arange(700, 1000))

    fit, val = carve_validation(train, 0.1, seed=0)
    assert len(val) == 70 and len(fit) == 630
    assert set(fit) | set(val) == set(train) and not set(fit) & set(val)
    assert not set(val) & set(test)
    with pytest.raises(ValueError, match="fraction"):
        random_split(10, 0, test_fraction=1.5)


def test_dataset_items():
    seq = analytic_sequence()
    bounds, labels = make_windows(seq, 256)
    train, test = random_split(len(bounds), seed=0)
    ds = WindowDataset(seq, bounds, labels, test, random_sampling=False)
    assert ds.num_points == 256 and len(ds) == len(test)
    item = ds[3]
    i = int(test[3])
    assert item["index"] == i
    start, stop = bounds[i]
    expected = window_points(
        seq.events.t[start:stop], seq.events.x[start:stop], seq.events.y[start:stop], 256, 240, 180
    )
    assert item["points"].dtype == torch.float32 and np.array_equal(item["points"].numpy(), expected)
    assert np.allclose(
        item["target"].numpy(), np.r_[labels.translation[i], labels.euler[i]].astype(np.float32)
    )
    assert np.array_equal(ds.window_events(3).t, seq.events.t[start:stop])
    assert ds.targets.shape == (len(test), 6)

    rnd = WindowDataset(seq, bounds, labels, train, random_sampling=True, seed=5)
    k = 7
    ev = rnd.window_events(k)
    a = rnd[k]["points"].numpy()
    assert np.array_equal(a, rnd[k]["points"].numpy())  # same seed and epoch: same draw
    rnd.set_epoch(1)
    b = rnd[k]["points"].numpy()
    assert not np.array_equal(a, b)
    assert np.all(np.diff(b[:, 2]) >= 0) and b[0, 2] == 0 and b[-1, 2] == 1  # re-sorted by time, normalised
    # N of the N + 1 events, in time order: the window's (x, y) sequence with exactly one event left out.
    window_xy = np.stack([ev.x / 240, ev.y / 180], axis=1).astype(np.float32)
    assert any(np.array_equal(np.delete(window_xy, j, axis=0), b[:, :2]) for j in range(len(ev)))
    loader = torch.utils.data.DataLoader(rnd, batch_size=8)
    batch = next(iter(loader))
    assert (
        batch["points"].shape == (8, 256, 3)
        and batch["target"].shape == (8, 6)
        and batch["index"].shape == (8,)
    )
