#include "wire.hpp"

#include <algorithm>
#include <cmath>
#include <cstdlib>
#include <set>

namespace pepnet::wire {

Pose from_message(const v1::Pose& m) {
  Pose p;
  p.seq = m.seq();
  p.timestamp_us = m.timestamp_us();
  p.translation = {m.translation().x(), m.translation().y(), m.translation().z()};
  p.quaternion = {m.quaternion().x(), m.quaternion().y(), m.quaternion().z(), m.quaternion().w()};
  p.euler = {m.euler().x(), m.euler().y(), m.euler().z()};
  p.compute_us = m.compute_us();
  p.queue_us = m.queue_us();
  p.batch_size = m.batch_size();
  return p;
}

std::string code_name(int code) {
  static const char* const names[] = {
      "ok",      "cancelled",    "unknown",      "invalid_argument", "deadline_exceeded", "not_found",
      "already_exists", "permission_denied", "resource_exhausted", "failed_precondition", "aborted",
      "out_of_range",   "unimplemented",     "internal",           "unavailable",         "data_loss",
      "unauthenticated"};
  return code >= 0 && code <= 16 ? names[code] : "unknown";
}

// Seconds from a Retry-After value (delay-seconds; an HTTP date is not worth parsing here).
static std::optional<double> retry_after(const std::string& value) {
  char* end = nullptr;
  const double s = std::strtod(value.c_str(), &end);
  if (value.empty() || end != value.c_str() + value.size() || !(s >= 0) || !std::isfinite(s)) return std::nullopt;
  return s;
}

PoseError from_status(const grpc::Status& status, const grpc::ClientContext& context) {
  std::string reason, field;
  std::optional<double> hint;
  for (const auto& [key, value] : context.GetServerTrailingMetadata()) {
    const std::string k(key.data(), key.size()), v(value.data(), value.size());
    if (k == "pepnet-reason") reason = v;
    if (k == "pepnet-field") field = v;
    if (k == "retry-after") hint = retry_after(v);
  }
  const int code = static_cast<int>(status.error_code());
  if (reason.empty()) reason = code_name(code);
  const std::string message = status.error_message().empty() ? code_name(code) : status.error_message();
  return PoseError(message, reason, field, code, std::nullopt, hint);
}

PoseError from_window_error(const v1::WindowError& e) {
  const std::string reason = e.reason().empty() ? code_name(e.code()) : e.reason();
  return PoseError(e.message(), reason, e.field(), e.code(), e.seq());
}

bool retryable(const PoseError& err) {
  using C = grpc::StatusCode;
  static const std::set<int> codes = {C::UNAVAILABLE, C::RESOURCE_EXHAUSTED, C::DEADLINE_EXCEEDED, C::INTERNAL,
                                      C::UNKNOWN,     C::ABORTED,            C::CANCELLED};
  static const std::set<std::string> final_reasons = {"invalid_argument", "malformed",     "unsupported_media_type",
                                                      "unauthenticated",  "unknown_model", "too_large"};
  return err.grpc_code && codes.count(*err.grpc_code) && !final_reasons.count(err.reason);
}

bool busy(const PoseError& err) {
  static const std::set<std::string> reasons = {"queue_full", "over_budget", "too_many_connections",
                                                "too_many_streams", "not_ready", "resource_exhausted",
                                                "unavailable"};
  return reasons.count(err.reason) > 0;
}

double delay_s(const Backoff& b, int failures, std::mt19937_64& rng) {
  if (failures <= 0) return 0.0;
  const double base = std::min(b.max_s, b.initial_s * std::pow(b.multiplier, failures - 1));
  return base * std::uniform_real_distribution<double>(1 - b.jitter, 1 + b.jitter)(rng);
}

}  // namespace pepnet::wire
