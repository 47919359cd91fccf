// PoseFilter: the one-euro filter over a stream of poses, the same rule as the reference
// (pepnet/filter.py, held to it by clients/vectors/filter.json; docs/CLIENTS.md, "Smoothing").
// Time is the pose's own timestamp; translation is filtered per axis, rotation on the manifold
// (increments as rotation vectors, q and -q the same input). Header-only, in pepnet_client::windowing.
#pragma once

#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <optional>
#include <sstream>
#include <stdexcept>
#include <string>
#include <utility>

#include "pepnet_client/pose.hpp"

namespace pepnet {

struct FilterParams {
  double min_cutoff = 2.0;         // Hz, the cutoff when still: lower is smoother and lags more
  double beta = 0.3;               // cutoff added per unit of speed (Hz per m/s, per rad/s)
  double d_cutoff = 4.0;           // Hz, the cutoff of the speed estimate itself
  int64_t reset_gap_us = 1000000;  // a pose this long after the previous one starts the filter over
};

using Vec3 = std::array<double, 3>;
using Quat = std::array<double, 4>;  // Hamilton, scalar last (x, y, z, w)

namespace filter_detail {

inline constexpr double kPi = 3.141592653589793;  // Python's math.pi, the same double

inline double alpha(double cutoff_hz, double dt_s) {
  const double r = 2.0 * kPi * cutoff_hz * dt_s;
  return r / (r + 1.0);
}

inline Quat mul(const Quat& a, const Quat& b) {
  return {a[3] * b[0] + a[0] * b[3] + a[1] * b[2] - a[2] * b[1],
          a[3] * b[1] - a[0] * b[2] + a[1] * b[3] + a[2] * b[0],
          a[3] * b[2] + a[0] * b[1] - a[1] * b[0] + a[2] * b[3],
          a[3] * b[3] - a[0] * b[0] - a[1] * b[1] - a[2] * b[2]};
}

// a^-1 b, in the hemisphere w >= 0 (the shorter way round).
inline Quat between(const Quat& a, const Quat& b) {
  const Quat d = mul({-a[0], -a[1], -a[2], a[3]}, b);
  return d[3] >= 0.0 ? d : Quat{-d[0], -d[1], -d[2], -d[3]};
}

// Rotation vector (axis * angle, radians) of a unit quaternion with w >= 0.
inline Vec3 log(const Quat& q) {
  const double n = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2]);
  if (n == 0.0) return {0.0, 0.0, 0.0};
  const double s = 2.0 * std::atan2(n, q[3]) / n;
  return {q[0] * s, q[1] * s, q[2] * s};
}

inline Quat exp(const Vec3& r) {
  const double angle = std::sqrt(r[0] * r[0] + r[1] * r[1] + r[2] * r[2]);
  if (angle == 0.0) return {0.0, 0.0, 0.0, 1.0};
  const double s = std::sin(angle / 2.0) / angle;
  return {r[0] * s, r[1] * s, r[2] * s, std::cos(angle / 2.0)};
}

inline std::string text(double v) {
  std::ostringstream out;
  out << v;
  return out.str();
}

}  // namespace filter_detail

// scipy's extrinsic 'xyz' Euler angles (radians) of a unit quaternion: the convention of Pose::euler.
inline Vec3 euler_xyz(const Quat& q) {
  const double x = q[0], y = q[1], z = q[2], w = q[3];
  return {std::atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)),
          std::asin(std::min(1.0, std::max(-1.0, 2.0 * (w * y - x * z)))),
          std::atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))};
}

// A one-euro filter over one stream of poses; update() or apply() them in stream order. Bad
// parameters or poses throw std::invalid_argument naming the field and the rule.
class PoseFilter {
 public:
  explicit PoseFilter(FilterParams params = {}) : p_(params) {
    using filter_detail::text;
    const std::pair<const char*, double> positive[] = {
        {"min_cutoff", p_.min_cutoff}, {"d_cutoff", p_.d_cutoff}, {"reset_gap_us", double(p_.reset_gap_us)}};
    for (const auto& [name, value] : positive) {
      if (!(value > 0)) throw std::invalid_argument(std::string(name) + ": must be > 0, got " + text(value));
    }
    if (!(p_.beta >= 0)) throw std::invalid_argument("beta: must be >= 0, got " + text(p_.beta));
  }

  const FilterParams& params() const { return p_; }

  // Forget the stream: the next pose starts the filter over.
  void reset() { t_us_.reset(); }

  // The filtered translation and quaternion after the pose at t_us (microseconds).
  std::pair<Vec3, Quat> update(int64_t t_us, const Vec3& x, const Quat& quaternion) {
    using namespace filter_detail;
    for (double v : x) {
      if (!std::isfinite(v)) throw std::invalid_argument("translation: must be finite, got " + text(v));
    }
    const Quat q = unit(quaternion);
    if (!t_us_ || t_us < *t_us_ || t_us - *t_us_ > p_.reset_gap_us) {
      t_us_ = t_us;
      x_ = x_raw_ = x;
      dx_ = w_ = {0.0, 0.0, 0.0};
      q_ = q_raw_ = q;
      return {x, q};
    }
    if (t_us > *t_us_) {
      const double dt = double(t_us - *t_us_) * 1e-6;
      const double a_d = alpha(p_.d_cutoff, dt);
      for (int i = 0; i < 3; ++i) {
        dx_[i] = dx_[i] + a_d * ((x[i] - x_raw_[i]) / dt - dx_[i]);
        x_[i] = x_[i] + alpha(p_.min_cutoff + p_.beta * std::abs(dx_[i]), dt) * (x[i] - x_[i]);
      }
      const Vec3 step = log(between(q_raw_, q));
      for (int i = 0; i < 3; ++i) w_[i] = w_[i] + a_d * (step[i] / dt - w_[i]);
      const double a = alpha(p_.min_cutoff + p_.beta * std::sqrt(w_[0] * w_[0] + w_[1] * w_[1] + w_[2] * w_[2]), dt);
      const Vec3 toward = log(between(q_, q));
      const Quat f = mul(q_, exp({a * toward[0], a * toward[1], a * toward[2]}));
      const double n = std::sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2] + f[3] * f[3]);
      q_ = {f[0] / n, f[1] / n, f[2] / n, f[3] / n};
      t_us_ = t_us;
      x_raw_ = x;
      q_raw_ = q;
    }
    const bool same = q_[0] * q[0] + q_[1] * q[1] + q_[2] * q[2] + q_[3] * q[3] >= 0.0;
    return {x_, same ? q_ : Quat{-q_[0], -q_[1], -q_[2], -q_[3]}};
  }

  // The pose with its translation and quaternion filtered and its Euler angles those of the result.
  Pose apply(Pose pose) {
    auto [x, q] = update(pose.timestamp_us, pose.translation, pose.quaternion);
    pose.translation = x;
    pose.quaternion = q;
    pose.euler = euler_xyz(q);
    return pose;
  }

 private:
  static Quat unit(const Quat& q) {
    const double norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    if (!std::isfinite(norm) || norm == 0.0) {
      throw std::invalid_argument("quaternion: must be finite with a nonzero norm, got [" +
                                  filter_detail::text(q[0]) + ", " + filter_detail::text(q[1]) + ", " +
                                  filter_detail::text(q[2]) + ", " + filter_detail::text(q[3]) + "]");
    }
    return {q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm};
  }

  FilterParams p_;
  std::optional<int64_t> t_us_;
  Vec3 x_{}, x_raw_{}, dx_{}, w_{};
  Quat q_{0.0, 0.0, 0.0, 1.0}, q_raw_{0.0, 0.0, 0.0, 1.0};
};

}  // namespace pepnet
