// The session's state and loop (see session.hpp for what it promises).
//
// Threads: the caller's thread runs the loop in next() and is the only one that changes the
// buffer's head, connects and drops calls. Each call has a writer thread (sends the buffered
// windows again, then pulls new ones from the source while slots are free: the Python session's
// request iterator) and a reader thread (moves answers to the loop; at the end of the call it joins
// the writer, takes the status and reports it). Policy::latest adds a pump thread that pulls the
// source eagerly. All state is guarded by one mutex and one condition variable; the source is
// pulled by one thread at a time (source_mutex_, always taken before mutex_).
#include <grpcpp/grpcpp.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <deque>
#include <exception>
#include <mutex>
#include <sstream>
#include <thread>

#include "pepnet/v1/pose_service.grpc.pb.h"
#include "pepnet_client/client.hpp"
#include "pepnet_client/session.hpp"
#include "wire.hpp"

namespace pepnet {

namespace {

using Clock = std::chrono::steady_clock;
using Request = v1::StreamPosesRequest;
using Response = v1::StreamPosesResponse;
using Message = std::shared_ptr<const Request>;  // shared, so a writer can send it unlocked

Clock::time_point after(Clock::time_point now, double seconds) {
  if (!std::isfinite(seconds)) return Clock::time_point::max();
  return now + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
}

Message request_of(const Window& w) {
  Request r;
  *r.mutable_window() = encode(w);
  return std::make_shared<const Request>(std::move(r));
}

struct Entry {
  uint64_t k;  // position in pull order
  uint64_t seq;
  Message message;
  Clock::time_point deadline;  // after it the window is given up
  int sends = 0;
};

struct Unsent {  // Policy::latest: pulled, waiting for a slot
  uint64_t seq;
  Message message;
};

// What a call's reader hands the loop: an answer, or (no answer) the end of the call.
struct Event {
  uint64_t gen;
  std::optional<Response> answer;
  std::optional<PoseError> failed;  // at the end: why, unless the call ended cleanly
};

struct Call {
  uint64_t gen = 0;
  grpc::ClientContext context;
  std::unique_ptr<v1::PoseService::Stub> stub;
  std::unique_ptr<grpc::ClientReaderWriter<Request, Response>> stream;
  bool ended = false;     // the reader saw the end (the writer stops)
  bool finished = false;  // the reader reported the end (its thread is done)
  std::thread writer, reader;
};

std::string seconds_text(double s) {
  std::ostringstream out;
  out << s;
  return out.str();
}

}  // namespace

class StreamSession::Core {
 public:
  Core(WindowSource source, Connection connection, StreamOptions options)
      : source_(std::move(source)), conn_(std::move(connection)), opt_(std::move(options)) {
    if (conn_.targets.empty()) throw std::invalid_argument("targets: give at least one gRPC target");
    if (opt_.max_in_flight < 1) throw std::invalid_argument("max_in_flight: must be at least 1, got 0");
    if (opt_.max_unsent < 1) throw std::invalid_argument("max_unsent: must be at least 1, got 0");
    if (opt_.max_failures < 0) {
      throw std::invalid_argument("max_failures: must be >= 0, got " + std::to_string(opt_.max_failures));
    }
    if (opt_.filter) filter_.emplace(*opt_.filter);
    rng_.seed(opt_.seed ? *opt_.seed : std::random_device{}());
    deadline_ = after(Clock::now(), opt_.timeout_s);
    if (opt_.policy == Policy::latest) pump_ = std::thread([this] { pump(); });
  }

  ~Core() { shutdown(); }

  std::optional<Answer> next() {
    std::unique_lock<std::mutex> lock(mutex_);
    while (true) {
      if (!ready_.empty()) {
        Answer a = std::move(ready_.front());
        ready_.pop_front();
        return a;
      }
      if (raise_ || done_) {
        std::exception_ptr err = std::exchange(raise_, nullptr);
        done_ = true;
        lock.unlock();
        shutdown();
        if (err) std::rethrow_exception(err);
        return std::nullopt;
      }
      reap();
      const auto now = Clock::now();
      if (now >= deadline_) {
        drop_call();
        give_up(true, now);
        raise_ = std::make_exception_ptr(
            PoseError("stream: the stream's deadline passed; every unanswered window was given up",
                      "deadline_exceeded", "", grpc::StatusCode::DEADLINE_EXCEEDED));
        continue;
      }
      give_up(false, now);
      if (!ready_.empty()) continue;
      if (finished()) {
        raise_ = std::exchange(source_error_, nullptr);
        done_ = !raise_;
        continue;
      }
      if (!call_ && now >= retry_at_) {
        connect(lock);
        progress_ = false;
      }
      if (events_.empty()) {
        cv_.wait_until(lock, wake_time(now));
        continue;
      }
      Event event = std::move(events_.front());
      events_.pop_front();
      if (event.gen != gen_) continue;  // from a call given up on
      if (!event.answer) {
        call_ended(event.failed);
        continue;
      }
      std::optional<Answer> out;
      try {
        out = take(*event.answer);
      } catch (const PoseError&) {
        drop_call();
        raise_ = std::current_exception();
        continue;
      }
      if (!out) continue;
      if (auto* err = std::get_if<PoseError>(&*out); err && wire::retryable(*err)) {
        // e.g. queue_full: this window and the ones behind it go again, after a pause
        drop_call();
        failures_ = progress_ ? 0 : failures_ + 1;
        retry_at_ = after(Clock::now(), std::max(err->retry_after_s.value_or(0.0), backoff()));
        continue;
      }
      progress_ = true;
      failures_ = 0;
      buffer_.pop_front();
      ++head_;
      cv_.notify_all();
      ++(std::holds_alternative<Pose>(*out) ? stats_.poses : stats_.refused);
      if (auto* pose = std::get_if<Pose>(&*out); pose && filter_) *pose = filter_->apply(*pose);
      return out;
    }
  }

  void shutdown() {
    std::unique_lock<std::mutex> lock(mutex_);
    closed_ = true;
    drop_call();
    std::vector<std::unique_ptr<Call>> calls = std::move(retired_);
    retired_.clear();
    lock.unlock();
    for (auto& c : calls) {
      c->context.TryCancel();
      if (c->reader.joinable()) c->reader.join();
    }
    if (pump_.joinable()) pump_.join();
    lock.lock();
    channel_.reset();
  }

  StreamStats stats() const {
    std::lock_guard<std::mutex> lock(mutex_);
    return stats_;
  }

  std::size_t buffered() const {
    std::lock_guard<std::mutex> lock(mutex_);
    return buffer_.size();
  }

 private:
  // --- the loop's helpers (called with mutex_ held) ---------------------------------------------

  bool finished() const { return source_done_ && buffer_.empty() && unsent_.empty(); }

  double backoff() { return wire::delay_s(opt_.backoff, std::max(failures_, 1), rng_); }

  // How long the loop may wait for an answer: until the next deadline or reconnect.
  Clock::time_point wake_time(Clock::time_point now) const {
    auto until = now + std::chrono::milliseconds(500);  // the source may finish while no call is open
    if (!call_) until = std::min(until, retry_at_);
    if (!buffer_.empty()) until = std::min(until, buffer_.front().deadline);
    return std::min(until, deadline_);
  }

  void call_ended(const std::optional<PoseError>& failed) {
    retired_.push_back(std::move(call_));
    reap();
    if (!failed && finished()) return;
    if (failed && !wire::retryable(*failed)) {
      raise_ = std::make_exception_ptr(*failed);
      return;
    }
    failures_ = progress_ ? 0 : failures_ + 1;
    if (opt_.max_failures > 0 && failures_ >= opt_.max_failures) {
      give_up(true, Clock::now());
      const std::string how = failed ? wire::code_name(*failed->grpc_code) : "an early end";
      raise_ = std::make_exception_ptr(PoseError(
          "stream: " + std::to_string(failures_) + " connections failed in a row, the last with " + how +
              "; every unanswered window was given up",
          "unavailable", "", failed ? failed->grpc_code : std::nullopt));
      return;
    }
    const double hint = failed ? failed->retry_after_s.value_or(0.0) : 0.0;
    retry_at_ = after(Clock::now(), std::max(hint, backoff()));
    // A fresh channel to the next target: gRPC's own reconnect backoff is slower than ours, and a
    // dead server's channel would keep failing fast.
    channel_.reset();
    target_index_ = (target_index_ + 1) % conn_.targets.size();
  }

  // The answer for the oldest window sent on this call; nullopt for a window given up already.
  std::optional<Answer> take(const Response& answer) {
    if (sent_.empty()) throw PoseError("stream: the server answered a window that was not sent", "internal");
    const uint64_t k = sent_.front();
    sent_.pop_front();
    if (k < head_) return std::nullopt;
    const Entry& entry = buffer_.front();
    if (answer.has_pose()) {
      if (answer.pose().seq() != entry.seq) {
        throw PoseError("stream: the server answered seq " + std::to_string(answer.pose().seq()) + " where seq " +
                            std::to_string(entry.seq) + " was due (answers must come in the order sent)",
                        "internal");
      }
      return wire::from_message(answer.pose());
    }
    return wire::from_window_error(answer.error());
  }

  // Report the oldest windows whose time ran out (or all unanswered ones).
  void give_up(bool everything, Clock::time_point now) {
    const std::string waited = everything ? "" : " within " + seconds_text(opt_.window_timeout_s) + " s";
    while (!buffer_.empty() && (everything || buffer_.front().deadline <= now)) {
      const uint64_t seq = buffer_.front().seq;
      buffer_.pop_front();
      ++head_;
      ++stats_.gave_up;
      ready_.push_back(
          PoseError("window " + std::to_string(seq) + ": not answered" + waited + "; given up", "gave_up", "",
                    std::nullopt, seq));
      cv_.notify_all();
    }
  }

  // --- calls ------------------------------------------------------------------------------------

  void connect(std::unique_lock<std::mutex>& lock) {
    const std::string& target = conn_.targets[target_index_];
    if (!channel_) {
      grpc::ChannelArguments args;
      args.SetInt(GRPC_ARG_INITIAL_RECONNECT_BACKOFF_MS, 100);
      args.SetInt(GRPC_ARG_MAX_RECONNECT_BACKOFF_MS, 1000);
      // Its own subchannels: from the process-wide pool a fresh channel would inherit the last
      // one's connection and its reconnect backoff, and a call could wait on that backoff.
      args.SetInt(GRPC_ARG_USE_LOCAL_SUBCHANNEL_POOL, 1);
      auto creds = conn_.credentials ? conn_.credentials : grpc::InsecureChannelCredentials();
      channel_ = grpc::CreateCustomChannel(target, creds, args);
    }
    auto call = std::make_unique<Call>();
    call->gen = ++gen_;
    sent_.clear();
    cv_.notify_all();
    if (!stats_.targets.empty()) ++stats_.reconnects;
    stats_.targets.push_back(target);
    for (const auto& [key, value] : conn_.metadata) call->context.AddMetadata(key, value);
    if (deadline_ != Clock::time_point::max()) {
      call->context.set_deadline(std::chrono::system_clock::now() + (deadline_ - Clock::now()));
    }
    call->stub = v1::PoseService::NewStub(channel_);
    lock.unlock();  // starting the call may wait on the network
    call->stream = call->stub->StreamPoses(&call->context);
    lock.lock();
    Call* c = call.get();
    c->writer = std::thread([this, c] { write(c); });
    c->reader = std::thread([this, c] { read(c); });
    call_ = std::move(call);
  }

  // Give up the current call: its writer stops, its answers are ignored, its threads are reaped.
  void drop_call() {
    ++gen_;
    cv_.notify_all();
    if (call_) {
      call_->context.TryCancel();
      retired_.push_back(std::move(call_));
    }
  }

  // Join the reader threads of calls that are over.
  void reap() {
    auto over = std::partition(retired_.begin(), retired_.end(), [](const auto& c) { return !c->finished; });
    for (auto it = over; it != retired_.end(); ++it) (*it)->reader.join();  // it holds no lock any more
    retired_.erase(over, retired_.end());
  }

  // --- the threads ------------------------------------------------------------------------------

  void read(Call* c) {
    Response answer;
    while (c->stream->Read(&answer)) {
      std::lock_guard<std::mutex> lock(mutex_);
      events_.push_back({c->gen, answer, std::nullopt});
      cv_.notify_all();
    }
    {
      std::lock_guard<std::mutex> lock(mutex_);
      c->ended = true;
      cv_.notify_all();
    }
    c->writer.join();  // Finish must not run beside a Write
    const grpc::Status status = c->stream->Finish();
    std::optional<PoseError> failed;
    if (!status.ok()) failed = wire::from_status(status, c->context);
    std::lock_guard<std::mutex> lock(mutex_);
    events_.push_back({c->gen, std::nullopt, failed});
    c->finished = true;
    cv_.notify_all();
  }

  // The windows of call c: the buffered ones again, then new ones while slots are free.
  void write(Call* c) {
    std::unique_lock<std::mutex> lock(mutex_);
    uint64_t cursor = head_;
    while (true) {
      if (gen_ != c->gen || closed_ || c->ended) return;
      cursor = std::max(cursor, head_);
      if (cursor < tail_) {
        Entry& entry = buffer_[cursor - head_];
        Message message = entry.message;
        sent_.push_back(cursor);
        ++stats_.sent;
        if (++entry.sends > 1) ++stats_.resent;
        lock.unlock();
        const bool ok = c->stream->Write(*message);
        lock.lock();
        if (!ok) return;  // the call failed; the reader reports how
        ++cursor;
      } else if (tail_ - head_ >= opt_.max_in_flight) {
        cv_.wait(lock);
      } else if (!unsent_.empty()) {
        Unsent u = std::move(unsent_.front());
        unsent_.pop_front();
        admit(u.seq, std::move(u.message));
      } else if (source_done_) {
        lock.unlock();
        c->stream->WritesDone();  // half-close: the server answers the rest and ends the call
        return;
      } else if (opt_.policy == Policy::latest) {
        cv_.wait(lock);
      } else {
        pull(lock, c->gen);
      }
    }
  }

  // One window from the source (Policy::all), one puller at a time; returns with the lock held.
  void pull(std::unique_lock<std::mutex>& lock, uint64_t gen) {
    lock.unlock();
    std::lock_guard<std::mutex> one_puller(source_mutex_);
    lock.lock();
    if (gen_ != gen || source_done_ || closed_) return;
    lock.unlock();
    std::optional<Window> window;
    std::exception_ptr err;
    try {
      window = source_();
    } catch (...) {  // the caller's own error: raised unchanged by the loop
      err = std::current_exception();
    }
    Message message = window ? request_of(*window) : nullptr;
    lock.lock();
    if (!window) return end_source(err);
    ++stats_.pulled;
    admit(window->seq, std::move(message));
  }

  // Policy::latest: pull the source as fast as it yields; keep the newest windows.
  void pump() {
    while (true) {
      std::optional<Window> window;
      std::exception_ptr err;
      try {
        window = source_();
      } catch (...) {
        err = std::current_exception();
      }
      Message message = window ? request_of(*window) : nullptr;
      std::lock_guard<std::mutex> lock(mutex_);
      if (closed_) return;
      if (!window) return end_source(err);
      ++stats_.pulled;
      if (unsent_.size() >= opt_.max_unsent) {
        unsent_.pop_front();
        ++stats_.dropped;
      }
      unsent_.push_back({window->seq, std::move(message)});
      cv_.notify_all();
    }
  }

  // Into the buffer: from now on the window is answered or given up.
  void admit(uint64_t seq, Message message) {
    buffer_.push_back({tail_++, seq, std::move(message), after(Clock::now(), opt_.window_timeout_s)});
    stats_.max_buffered = std::max(stats_.max_buffered, buffer_.size());
    cv_.notify_all();
  }

  void end_source(std::exception_ptr err) {
    source_done_ = true;
    source_error_ = err;
    cv_.notify_all();
  }

  WindowSource source_;
  const Connection conn_;
  const StreamOptions opt_;
  std::optional<PoseFilter> filter_;
  std::mt19937_64 rng_;
  Clock::time_point deadline_;

  mutable std::mutex mutex_;
  std::mutex source_mutex_;
  std::condition_variable cv_;
  StreamStats stats_;
  std::deque<Entry> buffer_;  // pulled, unanswered; buffer_[0] has k == head_
  uint64_t head_ = 0, tail_ = 0;
  std::deque<Unsent> unsent_;
  bool source_done_ = false;
  std::exception_ptr source_error_;
  uint64_t gen_ = 0;           // the current call's number; older writers and answers stop counting
  std::deque<uint64_t> sent_;  // k of each window sent on the current call, in order
  std::deque<Event> events_;
  std::deque<Answer> ready_;   // answers to hand out before anything else
  std::exception_ptr raise_;   // thrown once ready_ is empty
  bool done_ = false, closed_ = false, progress_ = false;
  int failures_ = 0;  // consecutive connections that ended without an answer
  Clock::time_point retry_at_{};
  std::shared_ptr<grpc::Channel> channel_;
  std::size_t target_index_ = 0;
  std::unique_ptr<Call> call_;
  std::vector<std::unique_ptr<Call>> retired_;  // dropped or ended calls whose threads may still run
  std::thread pump_;
};

StreamSession::StreamSession(WindowSource source, Connection connection, StreamOptions options)
    : core_(std::make_unique<Core>(std::move(source), std::move(connection), std::move(options))) {}
StreamSession::StreamSession(StreamSession&&) noexcept = default;
StreamSession& StreamSession::operator=(StreamSession&&) noexcept = default;
StreamSession::~StreamSession() = default;

std::optional<Answer> StreamSession::next() { return core_->next(); }
void StreamSession::close() { core_->shutdown(); }
StreamStats StreamSession::stats() const { return core_->stats(); }
std::size_t StreamSession::buffered() const { return core_->buffered(); }

}  // namespace pepnet
