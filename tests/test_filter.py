"""The pose filter for streams (pepnet/filter.py): a one-euro filter on translation and rotation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pepnet.filter import BETA, MIN_CUTOFF_HZ, RESET_GAP_US, PoseFilter, euler_xyz, smooth

DT_US = 1500  # the spacing of the model's windows in a stream


def _angle_deg(q: np.ndarray, r: np.ndarray) -> np.ndarray:
    """The rotation angle between unit quaternions, rows of [..., 4], in degrees (q and -q equal)."""
    dot = np.clip(np.abs(np.sum(q * r, axis=-1)), 0.0, 1.0)
    return np.degrees(2.0 * np.arccos(dot))


def _axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    axis = axis / np.linalg.norm(axis)
    half = np.asarray(angle)[..., None] / 2.0
    return np.concatenate([np.sin(half) * axis, np.cos(half)], axis=-1)


def _random_quaternions(rng: np.random.Generator, n: int, sigma_rad: float, base: np.ndarray) -> np.ndarray:
    """base rotated by small random rotations (rotation vectors of std sigma_rad per axis)."""
    rvs = rng.normal(0.0, sigma_rad, (n, 3))
    return np.array([_mul(_axis_angle(rv, np.linalg.norm(rv)), base) for rv in rvs])


def _mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ]
    )


def test_constant_pose_is_returned_unchanged():
    x = np.array([0.3, -1.2, 2.5])
    q = _axis_angle(np.array([1.0, 2.0, -0.5]), np.array(2.0))
    t = np.arange(200) * DT_US
    xs, qs = smooth(t, np.tile(x, (200, 1)), np.tile(q, (200, 1)))
    np.testing.assert_allclose(xs, np.tile(x, (200, 1)), rtol=0, atol=1e-12)
    np.testing.assert_allclose(qs, np.tile(q, (200, 1)), rtol=0, atol=1e-12)


def test_noisy_constant_pose_jitter_drops_tenfold():
    """The model's per-window noise (9 mm, 0.67 deg per axis) on a still camera: the window-to-window
    change drops at least 10x, and the error to the true pose at least 3x."""
    rng = np.random.default_rng(0)
    n = 2000
    x0 = np.array([0.1, 0.2, 0.3])
    q0 = _axis_angle(np.array([0.0, 1.0, 0.0]), np.array(0.7))
    xs = x0 + rng.normal(0.0, 0.009, (n, 3))
    qs = _random_quaternions(rng, n, 0.0116, q0)
    fx, fq = smooth(np.arange(n) * DT_US, xs, qs)
    settled = slice(200, None)  # after the first 0.3 s

    def jitter(x, q):
        step_t = np.linalg.norm(np.diff(x, axis=0), axis=1)
        return step_t[settled].mean(), _angle_deg(q[1:], q[:-1])[settled].mean()

    (raw_t, raw_r), (f_t, f_r) = jitter(xs, qs), jitter(fx, fq)
    assert f_t * 10 < raw_t and f_r * 10 < raw_r, (raw_t, f_t, raw_r, f_r)
    err_raw = np.median(np.linalg.norm(xs - x0, axis=1)[settled]), np.median(_angle_deg(qs, q0)[settled])
    err_f = np.median(np.linalg.norm(fx - x0, axis=1)[settled]), np.median(_angle_deg(fq, q0)[settled])
    assert err_f[0] * 3 < err_raw[0] and err_f[1] * 3 < err_raw[1], (err_raw, err_f)


def test_ramp_is_tracked_with_the_one_euro_lag():
    """A noiseless ramp at speed v: the speed estimate converges to v, so the filter lags by the
    low-pass's steady lag v / (2 pi (min_cutoff + beta v)), in translation and in rotation."""
    n = 1000
    t = np.arange(n) * DT_US
    v = 0.5  # m/s along x, and rad/s about z
    xs = np.zeros((n, 3))
    xs[:, 0] = v * t * 1e-6
    qs = _axis_angle(np.array([0.0, 0.0, 1.0]), v * t * 1e-6)
    fx, fq = smooth(t, xs, qs)
    lag = v / (2 * math.pi * (MIN_CUTOFF_HZ + BETA * v))
    np.testing.assert_allclose(xs[-1, 0] - fx[-1, 0], lag, rtol=0.02)
    np.testing.assert_allclose(fx[:, 1:], 0.0, atol=1e-15)
    # While the speed estimate rises the lag is larger, never above the still filter's.
    assert np.all(xs[:, 0] - fx[:, 0] <= v / (2 * math.pi * MIN_CUTOFF_HZ))
    np.testing.assert_allclose(_angle_deg(fq[-1], qs[-1]), math.degrees(lag), rtol=0.02)
    rot_axis = fq[-1, :3] / np.linalg.norm(fq[-1, :3])
    np.testing.assert_allclose(rot_axis, [0.0, 0.0, 1.0], atol=1e-12)  # it stays on the path's axis


def test_sign_flips_of_quaternions_change_nothing():
    rng = np.random.default_rng(1)
    n = 300
    t = np.arange(n) * DT_US
    xs = rng.normal(0.0, 0.01, (n, 3))
    qs = _random_quaternions(rng, n, 0.05, _axis_angle(np.array([1.0, 1.0, 0.0]), np.array(3.0)))
    signs = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    fx, fq = smooth(t, xs, qs)
    gx, gq = smooth(t, xs, qs * signs[:, None])
    np.testing.assert_array_equal(fx, gx)
    # The same rotations, each returned in the hemisphere of its input.
    np.testing.assert_allclose(gq, fq * signs[:, None], rtol=0, atol=1e-12)
    assert np.all(np.sum(gq * qs * signs[:, None], axis=1) > 0)
    np.testing.assert_allclose(np.linalg.norm(fq, axis=1), 1.0, atol=1e-12)


def test_a_gap_in_time_starts_over_at_the_new_pose():
    f = PoseFilter()
    q0, q1 = np.array([0, 0, 0, 1.0]), _axis_angle(np.array([0.0, 1.0, 0.0]), np.array(1.0))
    for i in range(100):
        f.update(i * DT_US, [0.0, 0.0, 0.0], q0)
    t_last = 99 * DT_US
    # Within the gap the filter still smooths; past it, the new pose is returned as is.
    x, q = f.update(t_last + RESET_GAP_US, [1.0, 2.0, 3.0], q1)
    assert 0 < x[0] < 1.0 and _angle_deg(q, q1) > 0.01
    x, q = f.update(t_last + 3 * RESET_GAP_US, [4.0, 5.0, 6.0], q0)
    np.testing.assert_array_equal(x, [4.0, 5.0, 6.0])
    np.testing.assert_array_equal(q, q0)
    x, q = f.update(t_last + 3 * RESET_GAP_US + DT_US, [4.0, 5.0, 6.0], q0)
    np.testing.assert_allclose(x, [4.0, 5.0, 6.0], atol=1e-12)


def test_equal_times_keep_the_estimate_and_earlier_times_start_over():
    f = PoseFilter()
    f.update(0, [0.0, 0.0, 0.0], [0, 0, 0, 1.0])
    x1, q1 = f.update(DT_US, [0.01, 0.0, 0.0], [0, 0, 0.01, 1.0])
    # The same time again: no time has passed, the estimate stays (and its state too).
    x2, q2 = f.update(DT_US, [5.0, 5.0, 5.0], [1.0, 0, 0, 0])
    np.testing.assert_array_equal(x2, x1)
    np.testing.assert_allclose(np.abs(q2 @ q1), 1.0, atol=1e-15)
    g = PoseFilter()
    g.update(0, [0.0, 0.0, 0.0], [0, 0, 0, 1.0])
    x_g, _ = g.update(DT_US, [0.01, 0.0, 0.0], [0, 0, 0.01, 1.0])
    x3, _ = f.update(2 * DT_US, [0.02, 0.0, 0.0], [0, 0, 0.0, 1.0])
    x_g, _ = g.update(2 * DT_US, [0.02, 0.0, 0.0], [0, 0, 0.0, 1.0])
    np.testing.assert_array_equal(x3, x_g)
    # Time going backwards is a new stream: the pose itself.
    x4, q4 = f.update(0, [7.0, 8.0, 9.0], [0, 0, 0, -2.0])
    np.testing.assert_array_equal(x4, [7.0, 8.0, 9.0])
    np.testing.assert_array_equal(q4, [0, 0, 0, -1.0])


def test_reset_forgets_the_stream():
    f = PoseFilter()
    f.update(0, [0.0, 0.0, 0.0], [0, 0, 0, 1.0])
    f.update(DT_US, [1.0, 0.0, 0.0], [0, 0, 0, 1.0])
    f.reset()
    x, _ = f.update(2 * DT_US, [1.0, 0.0, 0.0], [0, 0, 0, 1.0])
    np.testing.assert_array_equal(x, [1.0, 0.0, 0.0])


def test_euler_angles_are_scipys_extrinsic_xyz():
    from scipy.spatial.transform import Rotation

    rotations = Rotation.random(500, random_state=2)
    near_lock = Rotation.from_euler("xyz", [[0.3, math.pi / 2 - 1e-6, -1.0], [2.0, -math.pi / 2 + 1e-6, 0.5]])
    for r in [*rotations, *near_lock]:
        q = r.as_quat()
        np.testing.assert_allclose(euler_xyz(q), r.as_euler("xyz"), rtol=0, atol=1e-6)
        np.testing.assert_allclose(euler_xyz(-3.0 * q), euler_xyz(q), rtol=0, atol=1e-9)  # asin near 1


_Q = [0, 0, 0, 1]


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: PoseFilter(min_cutoff=0), "min_cutoff: must be > 0, got 0"),
        (lambda: PoseFilter(beta=-1), "beta: must be >= 0, got -1"),
        (lambda: PoseFilter().update(0, [0, 0], _Q), r"translation: must hold 3 numbers, got shape \(2,\)"),
        (lambda: PoseFilter().update(0, [0, 0, np.nan], _Q), "translation: must be finite"),
        (lambda: PoseFilter().update(0, [0, 0, 0], [0, 0, 0, 0]), "quaternion: must be finite with a"),
        (lambda: smooth([0, 1], np.zeros((2, 3)), np.zeros((3, 4))), r"quaternion: must be \[2, 4\], got"),
        (lambda: smooth([0.5], np.zeros((1, 3)), [_Q]), "t_us: must be 1-D integer microseconds"),
        (lambda: smooth([0, 1], np.zeros((2, 3)), [_Q, [0, 0, 0, 0]]), "nonzero norm, got .* at index 1"),
    ],
)
def test_bad_input_names_the_field_and_rule(call, match):
    with pytest.raises(ValueError, match=match):
        call()
