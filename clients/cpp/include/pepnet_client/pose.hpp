// What the server answers: typed poses, and the one error type of the SDK (the other SDKs' PoseError).
#pragma once

#include <array>
#include <cstdint>
#include <optional>
#include <stdexcept>
#include <string>
#include <variant>

namespace pepnet {

// The camera pose at a window's last event.
struct Pose {
  uint64_t seq = 0;                       // the window's seq, as sent
  int64_t timestamp_us = 0;               // the window's last timestamp
  std::array<double, 3> translation{};    // metres
  std::array<double, 4> quaternion{};     // Hamilton, scalar last (x, y, z, w)
  std::array<double, 3> euler{};          // radians, the model's Euler angles (x, y, z)
  uint32_t compute_us = 0;                // the server's model time for the batch that held this window
  uint32_t queue_us = 0;                  // time the window waited in the server's batching queue
  uint32_t batch_size = 0;                // windows in that batch
};

// The server refused a call or a window, or could not be reached, or a stream gave a window up.
// what(): the server's `field: rule` text. reason: the server's kind of error ("invalid_argument",
// "queue_full", "unavailable", "gave_up", "deadline_exceeded", ...). grpc_code: the status code
// (grpc::StatusCode's value). seq: the window, for an answer inside a stream. retry_after_s: the
// server's hint (the `retry-after` trailer) when it was busy or not ready.
class PoseError : public std::runtime_error {
 public:
  explicit PoseError(const std::string& message, std::string reason = {}, std::string field = {},
                     std::optional<int> grpc_code = {}, std::optional<uint64_t> seq = {},
                     std::optional<double> retry_after_s = {})
      : std::runtime_error(message),
        reason(std::move(reason)),
        field(std::move(field)),
        grpc_code(grpc_code),
        seq(seq),
        retry_after_s(retry_after_s) {}

  std::string reason;
  std::string field;  // the offending field, e.g. "windows[1].x"; empty when none
  std::optional<int> grpc_code;
  std::optional<uint64_t> seq;
  std::optional<double> retry_after_s;
};

// One answer per window of a stream: its pose, or why it has none (refused by the server: the
// rule it broke; or reason "gave_up": not answered within the window's deadline).
using Answer = std::variant<Pose, PoseError>;

}  // namespace pepnet
