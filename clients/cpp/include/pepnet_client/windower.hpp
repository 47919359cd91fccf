// Cutting the device's event stream into windows: the rule of pepnet/events.py (cut_windows,
// sample_indices, relative_points), header-only and without dependencies.
//
// Windows are consecutive and do not overlap; a window closes at the first event that makes it
// hold more than N events, so each holds N + 1 events (the server samples it to N and answers with
// the pose at its last event). Events arrive in chunks of any size; the incomplete tail (at most N
// events) waits for the next chunk. The shared vectors in clients/vectors hold this file to the
// reference rule, bit for bit.
//
// Speed: each event is copied once, from the caller's chunk straight into the window it belongs
// to (a memmove when the caller's types are the wire's: int64 t, uint16 x/y, uint8 p), and int64 t
// is range-checked in the copy while it is in cache; a window's arrays are allocated once, at their
// final size. Nothing is allocated per event, and the checks and the sampling have no branch per
// event (they vectorise).
#pragma once

#include <algorithm>
#include <charconv>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <iterator>
#include <limits>
#include <optional>
#include <stdexcept>
#include <string>
#include <type_traits>
#include <utility>
#include <vector>

namespace pepnet {

// A window of M events in the wire's types (proto/pepnet/v1/pose_service.proto).
struct Window {
  std::vector<int64_t> t;   // microseconds, non-decreasing
  std::vector<uint16_t> x;  // pixel column
  std::vector<uint16_t> y;  // pixel row
  std::vector<uint8_t> p;   // polarities; empty when the stream sends none
  uint64_t seq = 0;         // the window's number in the stream, echoed in its pose

  std::size_t size() const { return t.size(); }
  bool has_polarity() const { return !p.empty(); }
  // The last event's time: the pose the server answers is the pose at it.
  int64_t timestamp_us() const { return t.back(); }
};

// Where a stream session pulls its windows from: a window, or std::nullopt at the end.
using WindowSource = std::function<std::optional<Window>()>;

// A read-only view of `size` values at `data`, for arrays that are not containers:
// `windower.push(pepnet::view(t, n), pepnet::view(x, n), pepnet::view(y, n))`.
template <class V>
struct View {
  const V* ptr;
  std::size_t count;
  const V* data() const { return ptr; }
  std::size_t size() const { return count; }
};
template <class V>
View<V> view(const V* data, std::size_t size) {
  return {data, size};
}

// The input rules of every SDK (docs/CLIENTS.md, clients/vectors/refusals.json): integer values in
// these ranges, of any arithmetic type (a double array of whole microseconds is fine; seconds are
// not). t stops at 2^53 - 1 us (285 years), where JavaScript's numbers stop being exact.
inline constexpr int64_t kMaxT = (int64_t{1} << 53) - 1;

namespace detail {

template <class C>
using value_of = std::remove_cv_t<std::remove_reference_t<decltype(*std::data(std::declval<const C&>()))>>;

// Python's way of showing the offending value: integers as integers, other floats shortest.
template <class V>
std::string shown(V v) {
  if constexpr (std::is_floating_point_v<V>) {
    char buf[400];
    const double d = static_cast<double>(v);
    auto fmt = std::isfinite(d) && d == std::floor(d) ? std::chars_format::fixed : std::chars_format::general;
    auto end = fmt == std::chars_format::fixed ? std::to_chars(buf, buf + sizeof buf, d, fmt, 0).ptr
                                               : std::to_chars(buf, buf + sizeof buf, d).ptr;
    return std::string(buf, end);
  } else if constexpr (std::is_signed_v<V>) {
    return std::to_string(static_cast<long long>(v));
  } else {
    return std::to_string(static_cast<unsigned long long>(v));
  }
}

// Integers: v is in [lo, hi] when neither v - lo nor hi - v is negative. In wrapping uint64
// arithmetic (exact for every integer type since hi - lo < 2^63) that is the sign bit of
// range_bits: adds, subtracts and ors, which vectorise even on baseline x86-64 (no 64-bit compare).
template <class V>
uint64_t range_bits(V v, int64_t lo, int64_t hi) {
  const uint64_t u = static_cast<uint64_t>(v);
  return (u - static_cast<uint64_t>(lo)) | (static_cast<uint64_t>(hi) - u);
}

template <class V>
bool outside(V v, int64_t lo, int64_t hi) {
  if constexpr (std::is_floating_point_v<V>) {
    // !(a <= b) is also true for NaN
    return !(std::isfinite(v) && v == std::floor(v) && v >= static_cast<V>(lo) && v <= static_cast<V>(hi));
  } else {
    return range_bits(v, lo, hi) >> 63;
  }
}

// Names the first value outside [lo, hi] of a column that has one.
template <class V>
[[noreturn]] void refuse_column(const char* name, const V* v, int64_t lo, int64_t hi) {
  std::size_t i = 0;
  while (!outside(v[i], lo, hi)) ++i;
  throw std::invalid_argument(std::string(name) + ": must hold integers in [" + std::to_string(lo) + ", " +
                              std::to_string(hi) + "], got " + shown(v[i]) + " at index " + std::to_string(i));
}

// Refuses a column with a value outside [lo, hi] (or not integral), naming the first one.
template <class V>
void check_column(const char* name, const V* v, std::size_t count, int64_t lo, int64_t hi) {
  static_assert(std::is_arithmetic_v<V> && !std::is_same_v<V, bool>, "event columns hold numbers");
  if constexpr (std::is_integral_v<V>) {
    using L = std::numeric_limits<V>;
    if (static_cast<long double>(L::min()) >= lo && static_cast<long double>(L::max()) <= hi) return;
  }
  // One pass without an early exit (the compiler vectorises it), a second only to name the value.
  bool bad = false;
  if constexpr (std::is_integral_v<V>) {
    uint64_t bits = 0;
    for (std::size_t i = 0; i < count; ++i) bits |= range_bits(v[i], lo, hi);
    bad = bits >> 63;
  } else {
    for (std::size_t i = 0; i < count; ++i) bad |= outside(v[i], lo, hi);
  }
  if (bad) refuse_column(name, v, lo, hi);
}

// dst += src[0..count), converted; a memmove when the types are the same.
template <class D, class S>
void append(std::vector<D>& dst, const S* src, std::size_t count) {
  if constexpr (std::is_same_v<D, S>) {
    dst.insert(dst.end(), src, src + count);
  } else {
    const std::size_t at = dst.size();
    dst.resize(at + count);
    for (std::size_t i = 0; i < count; ++i) dst[at + i] = static_cast<D>(src[i]);
  }
}

// The input rules but t's values: x, y, p, then the lengths. Where one is broken, t's values are
// checked first, so that the message is the one of the other SDKs' order (t, x, y, p, lengths).
template <class TC, class XC, class YC, class PC>
void check_chunk_but_t(const TC& t, const XC& x, const YC& y, const PC& p, bool with_p) {
  try {
    check_column("x", std::data(x), std::size(x), 0, 0xFFFF);
    check_column("y", std::data(y), std::size(y), 0, 0xFFFF);
    if (with_p) check_column("p", std::data(p), std::size(p), 0, 0xFF);
    const std::size_t m = std::size(t);
    if (std::size(x) != m || std::size(y) != m || (with_p && std::size(p) != m)) {
      std::string got =
          "t " + std::to_string(m) + ", x " + std::to_string(std::size(x)) + ", y " + std::to_string(std::size(y));
      if (with_p) got += ", p " + std::to_string(std::size(p));
      throw std::invalid_argument("events: t, x, y (and p) need the same length, got " + got);
    }
  } catch (const std::invalid_argument&) {
    check_column("t", std::data(t), std::size(t), -kMaxT, kMaxT);
    throw;
  }
}

template <class TC, class XC, class YC, class PC>
void check_chunk(const TC& t, const XC& x, const YC& y, const PC& p, bool with_p) {
  check_column("t", std::data(t), std::size(t), -kMaxT, kMaxT);
  check_chunk_but_t(t, x, y, p, with_p);
}

struct NoPolarity {
  const uint8_t* data() const { return nullptr; }
  std::size_t size() const { return 0; }
};

}  // namespace detail

// Calls f(i, k) for i = 0..n-1 with k = floor(i * m / n): the events kept when a window of m >= n
// events is sampled to n. No division per point: k advances by m / n, and by one more each time
// the remainder carries; between carries the inner loop is a plain strided loop the compiler
// unrolls, and vectorises when the stride is one (n <= m < 2n; for the usual m = n + 1 there is no
// carry at all: k = i).
template <class F>
void for_each_sample(std::size_t m, std::size_t n, F&& f) {
  const std::size_t step = m / n, rest = m % n;
  std::size_t i = 0, k = 0, carry = 0;  // k = floor(i * m / n), carry = (i * m) mod n
  while (i < n) {
    // points before the next carry: the smallest j with carry + j * rest >= n, at most n - i
    const std::size_t run = rest == 0 ? n - i : std::min(n - i, (n - carry + rest - 1) / rest);
    if (step == 1) {
      for (std::size_t j = 0; j < run; ++j) f(i + j, k + j);
    } else {
      for (std::size_t j = 0; j < run; ++j) f(i + j, k + j * step);
    }
    i += run;
    k += run * step;
    carry += run * rest;
    if (carry >= n) {
      carry -= n;
      ++k;
    }
  }
}

inline void check_sample_size(std::size_t m, std::size_t n) {
  if (n < 1 || n > m) {
    throw std::invalid_argument("n: must be in [1, " + std::to_string(m) + "] for a window of " + std::to_string(m) +
                                " events, got " + std::to_string(n));
  }
}

// floor(i * m / n), i = 0..n-1.
inline std::vector<int64_t> sample_indices(std::size_t m, std::size_t n) {
  check_sample_size(m, n);
  std::vector<int64_t> out(n);
  for_each_sample(m, n, [&](std::size_t i, std::size_t k) { out[i] = static_cast<int64_t>(k); });
  return out;
}

// The model's input for a window, float32 [n, 3] row-major, of (x px, y px, t us since the first
// kept event), written to out[0 .. 3n): what the server does before the model, and what the Open
// Inference Protocol route takes. t - t0 is rounded from the exact integer to float once, as numpy
// does: through int32 when it fits (the same single rounding, and a conversion baseline x86-64
// vectorises, which int64 to float is not), else from int64, in a second pass over the window only
// when one of its events is 2^31 us (36 minutes) or more from the first.
inline void relative_points(const Window& w, std::size_t n, float* out) {
  check_sample_size(w.size(), n);
  const int64_t* t = w.t.data();
  const uint16_t* x = w.x.data();
  const uint16_t* y = w.y.data();
  const int64_t t0 = t[0];  // index floor(0 * m / n) = 0
  // nonzero when some t - t0 is outside int32; a type no column has, so that its updates cannot
  // alias the columns (for the vectoriser), and the columns captured by value for the same reason
  uint32_t wide = 0;
  for_each_sample(w.size(), n, [=, &wide](std::size_t i, std::size_t k) {
    const int64_t dt = t[k] - t0;  // |t| <= kMaxT: no overflow
    out[3 * i] = static_cast<float>(x[k]);
    out[3 * i + 1] = static_cast<float>(y[k]);
    out[3 * i + 2] = static_cast<float>(static_cast<int32_t>(dt));  // wraps if wide: redone below
    wide |= static_cast<uint32_t>((static_cast<uint64_t>(dt) + (uint64_t{1} << 31)) >> 32);  // |dt| < 2^55
  });
  if (wide) {
    for_each_sample(w.size(), n, [&](std::size_t i, std::size_t k) { out[3 * i + 2] = static_cast<float>(t[k] - t0); });
  }
}

inline std::vector<float> relative_points(const Window& w, std::size_t n) {
  std::vector<float> out(3 * n);
  relative_points(w, n, out.data());
  return out;
}

// Streaming windows of n + 1 events: push chunks of any size, get the windows they complete.
// Windows are numbered (seq) from first_seq on, in stream order. A refused chunk (std::invalid_argument
// naming the field and the rule, as in the other SDKs) changes nothing.
class Windower {
 public:
  explicit Windower(std::size_t n, uint64_t first_seq = 0) : n_(n), next_seq_(first_seq) {
    if (n == 0) throw std::invalid_argument("n: must be positive, got 0");
    start_window();
  }

  std::size_t n() const { return n_; }
  uint64_t next_seq() const { return next_seq_; }
  // Events waiting in the incomplete tail (0..n).
  std::size_t pending() const { return current_.size(); }

  // Containers (std::vector, std::array, C arrays, View) of any arithmetic types, in time order.
  template <class TC, class XC, class YC>
  std::vector<Window> push(const TC& t, const XC& x, const YC& y) {
    return push_columns(t, x, y, detail::NoPolarity{}, false);
  }
  template <class TC, class XC, class YC, class PC>
  std::vector<Window> push(const TC& t, const XC& x, const YC& y, const PC& p) {
    return push_columns(t, x, y, p, true);
  }

 private:
  template <class TC, class XC, class YC, class PC>
  std::vector<Window> push_columns(const TC& t, const XC& x, const YC& y, const PC& p, bool with_p) {
    // t in the wire's int64 (the usual case) is checked in the windows it is copied to, while they
    // are in cache, instead of in a pass of its own over the caller's chunk; other types before.
    constexpr bool check_t_copied = std::is_same_v<detail::value_of<TC>, int64_t>;
    if constexpr (!check_t_copied) detail::check_column("t", std::data(t), std::size(t), -kMaxT, kMaxT);
    detail::check_chunk_but_t(t, x, y, p, with_p);
    if (with_p_ && *with_p_ != with_p) {
      throw std::invalid_argument(std::string("p: this stream's first chunk came ") + (*with_p_ ? "with" : "without") +
                                  " polarities; every chunk must do the same");
    }
    const std::optional<bool> had_p = with_p_;
    const std::size_t held = current_.size(), count = std::size(t), size = n_ + 1;
    with_p_ = with_p;
    std::vector<Window> done;
    done.reserve((held + count) / size);
    uint64_t t_bits = 0;  // detail::range_bits of every t copied, or-ed
    for (std::size_t at = 0; at < count;) {
      const std::size_t take = std::min(size - current_.size(), count - at);
      detail::append(current_.t, std::data(t) + at, take);
      if constexpr (check_t_copied) {
        const int64_t* copied = current_.t.data() + current_.t.size() - take;
        for (std::size_t i = 0; i < take; ++i) t_bits |= detail::range_bits(copied[i], -kMaxT, kMaxT);
      }
      detail::append(current_.x, std::data(x) + at, take);
      detail::append(current_.y, std::data(y) + at, take);
      if (with_p) detail::append(current_.p, std::data(p) + at, take);
      at += take;
      if (current_.size() == size) {
        current_.seq = next_seq_++;
        done.push_back(std::move(current_));
        start_window();
      }
    }
    if (t_bits >> 63) {  // a t out of range: back to the state before the push, then refuse it
      if (!done.empty()) current_ = std::move(done.front());  // it starts with the tail held before
      current_.t.resize(held), current_.x.resize(held), current_.y.resize(held);
      if (with_p) current_.p.resize(held);
      next_seq_ -= done.size();
      with_p_ = had_p;
      detail::refuse_column("t", std::data(t), -kMaxT, kMaxT);
    }
    return done;
  }

  // The next window gets its arrays at their final size now, so appending never reallocates.
  void start_window() {
    current_ = Window{};
    current_.t.reserve(n_ + 1);
    current_.x.reserve(n_ + 1);
    current_.y.reserve(n_ + 1);
    if (with_p_.value_or(true)) current_.p.reserve(n_ + 1);
  }

  std::size_t n_;
  uint64_t next_seq_;
  std::optional<bool> with_p_;  // unset until the first push says whether p is sent
  Window current_;              // the incomplete tail: the start of the next window
};

// A window from arrays of your own, checked like the windower's input.
template <class TC, class XC, class YC, class PC = detail::NoPolarity>
Window make_window(uint64_t seq, const TC& t, const XC& x, const YC& y, const PC& p = {}) {
  const bool with_p = !std::is_same_v<PC, detail::NoPolarity>;
  detail::check_chunk(t, x, y, p, with_p);
  Window w;
  w.seq = seq;
  detail::append(w.t, std::data(t), std::size(t));
  detail::append(w.x, std::data(x), std::size(x));
  detail::append(w.y, std::data(y), std::size(y));
  if (with_p) detail::append(w.p, std::data(p), std::size(p));
  return w;
}

}  // namespace pepnet
