// StreamSession: a gRPC pose stream that survives server drains, crashes and restarts, with the
// rules of the Python and TypeScript sessions (docs/CLIENTS.md, "Streams that never lose a window").
//
// Every window pulled from the source stays in a bounded buffer until its answer arrives. When the
// stream fails (the server drains on SIGTERM, is killed, restarts, refuses a window as busy), the
// session reconnects with jittered exponential backoff, to the next target of its list, and resends
// the buffered windows first. The server answers a stream's windows in the order they were sent, so
// an answer always belongs to the oldest unanswered window: each window gets exactly one answer, in
// the source's order: a Pose, a PoseError with the server's rule for a window it refused, or a
// PoseError with reason "gave_up" for a window not answered within window_timeout_s.
#pragma once

#include <cstddef>
#include <cstdint>
#include <iterator>
#include <limits>
#include <memory>
#include <optional>
#include <string>
#include <utility>
#include <vector>

#include "pepnet_client/filter.hpp"
#include "pepnet_client/pose.hpp"
#include "pepnet_client/windower.hpp"

namespace grpc {
class ChannelCredentials;
}

namespace pepnet {

inline constexpr double kNever = std::numeric_limits<double>::infinity();

// Delay before the k-th consecutive failed attempt: min(max_s, initial_s * multiplier^(k-1)), times
// a uniform factor in [1 - jitter, 1 + jitter].
struct Backoff {
  double initial_s = 0.05;
  double max_s = 2.0;
  double multiplier = 2.0;
  double jitter = 0.2;
};

enum class Policy {
  all,     // every window is sent; the source is pulled only when a slot is free (backpressure)
  latest,  // real time: the source is pulled eagerly, the oldest unsent windows are dropped
};

struct StreamOptions {
  std::vector<std::string> fallback_targets;  // tried after the client's target, round robin
  std::size_t max_in_flight = 32;             // unanswered windows at most
  Policy policy = Policy::all;
  std::size_t max_unsent = 1;                 // Policy::latest: windows waiting for a slot
  double window_timeout_s = -1;               // given up after this long; < 0: the client's timeout_s
  double timeout_s = kNever;                  // the whole stream's deadline
  Backoff backoff;
  int max_failures = 0;                       // connections in a row without an answer; 0: no limit
  std::optional<uint64_t> seed;               // of the backoff's jitter
  std::optional<FilterParams> filter;         // smooth the poses handed out with a PoseFilter of these
};

struct StreamStats {
  uint64_t pulled = 0;   // windows taken from the source
  uint64_t sent = 0;     // window messages handed to gRPC, resends included
  uint64_t resent = 0;   // of which resends after a reconnect
  uint64_t poses = 0;
  uint64_t refused = 0;  // windows the server refused (a PoseError with its rule)
  uint64_t gave_up = 0;  // windows not answered in time (a PoseError, reason "gave_up")
  uint64_t dropped = 0;  // Policy::latest: windows dropped unsent because the server fell behind
  uint64_t reconnects = 0;
  std::size_t max_buffered = 0;  // the most unanswered windows held at once
  std::vector<std::string> targets;  // the target of each connection, in order
};

// How a session reaches its servers (PoseClient fills it in).
struct Connection {
  std::vector<std::string> targets;
  std::vector<std::pair<std::string, std::string>> metadata;  // e.g. authorization: Bearer ...
  std::shared_ptr<grpc::ChannelCredentials> credentials;      // null: insecure
};

// Call next() (or iterate) for one answer per window, in the source's order.
//
// next() returns std::nullopt once every window is answered. It throws PoseError with reason
// "deadline_exceeded" when timeout_s passes (after handing out every unanswered window as given
// up), PoseError "unavailable" after max_failures failed connections in a row, the PoseError of a
// call no retry can fix (unauthenticated, malformed), and the source's own exception, unchanged,
// after the windows already taken have been answered. Destroying the session or close() cancels
// the call at once (a source that blocks forever keeps close() waiting for it).
class StreamSession {
 public:
  StreamSession(WindowSource source, Connection connection, StreamOptions options);
  StreamSession(StreamSession&&) noexcept;
  StreamSession& operator=(StreamSession&&) noexcept;
  ~StreamSession();

  std::optional<Answer> next();
  void close();
  StreamStats stats() const;
  std::size_t buffered() const;  // windows pulled and not yet answered

  // for (const pepnet::Answer& answer : session) ...
  class iterator {
   public:
    using iterator_category = std::input_iterator_tag;
    using value_type = Answer;
    using difference_type = std::ptrdiff_t;
    using pointer = const Answer*;
    using reference = const Answer&;
    iterator() = default;
    explicit iterator(StreamSession* s) : session_(s) { ++*this; }
    const Answer& operator*() const { return *current_; }
    const Answer* operator->() const { return &*current_; }
    iterator& operator++() {
      current_ = session_->next();
      if (!current_) session_ = nullptr;
      return *this;
    }
    bool operator==(const iterator& other) const { return session_ == other.session_; }
    bool operator!=(const iterator& other) const { return session_ != other.session_; }

   private:
    StreamSession* session_ = nullptr;
    std::optional<Answer> current_;
  };
  iterator begin() { return iterator(this); }
  iterator end() { return {}; }

 private:
  class Core;
  std::unique_ptr<Core> core_;
};

// A source over windows you already hold (in order).
inline WindowSource windows_of(std::vector<Window> windows) {
  auto state = std::make_shared<std::pair<std::vector<Window>, std::size_t>>(std::move(windows), 0);
  return [state]() -> std::optional<Window> {
    if (state->second == state->first.size()) return std::nullopt;
    return std::move(state->first[state->second++]);
  };
}

}  // namespace pepnet
