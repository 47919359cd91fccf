// Event files in: an IJRR / RPG events.txt (one event per line, `t x y p`, t in seconds as decimal
// text), header-only, with the rules of the other SDKs' readers (pepnet_client.files, files.ts).
//
// t becomes integer microseconds exactly: the digits are read as written and rounded half up at
// the microsecond, as the server's reader does. The float shortcut (t_s * 1e6 truncated) turns
// 43.499029 s into 43499028 us, one microsecond early, on about half of the events of most of our
// fixture files. clients/vectors/reader.json holds the cases every SDK must get right.
#pragma once

#include <cctype>
#include <charconv>
#include <cstddef>
#include <cstdint>
#include <deque>
#include <fstream>
#include <memory>
#include <optional>
#include <stdexcept>
#include <string>
#include <string_view>
#include <vector>

#include "pepnet_client/windower.hpp"

namespace pepnet {

// Seconds as decimal text (digits, optionally a point and more digits) -> integer microseconds,
// rounded half up; std::invalid_argument otherwise.
inline int64_t micros(std::string_view text) {
  const auto quoted = [&] { return "\"" + std::string(text) + "\""; };
  const std::size_t dot = text.find('.');
  const std::string_view whole = text.substr(0, dot);
  const std::string_view frac = dot == std::string_view::npos ? std::string_view{} : text.substr(dot + 1);
  const auto digits_only = [](std::string_view s) {
    for (char c : s)
      if (c < '0' || c > '9') return false;
    return true;
  };
  if (whole.empty() || !digits_only(whole) || !digits_only(frac)) {
    throw std::invalid_argument("not a number of seconds: " + quoted());
  }
  const std::size_t first = std::min(whole.find_first_not_of('0'), whole.size());
  // 9007199254 s is the last whole second below 2^53 us
  if (whole.size() - first > 10) throw std::invalid_argument("seconds beyond 2^53 - 1 us: " + quoted());
  int64_t seconds = 0;
  for (char c : whole.substr(first)) seconds = seconds * 10 + (c - '0');
  int64_t us = 0;
  for (std::size_t i = 0; i < 6; ++i) us = us * 10 + (i < frac.size() ? frac[i] - '0' : 0);
  const bool round_up = frac.size() > 6 && frac[6] >= '5';
  const int64_t total = seconds * 1'000'000 + us + (round_up ? 1 : 0);
  if (total > kMaxT) throw std::invalid_argument("seconds beyond 2^53 - 1 us: " + quoted());
  return total;
}

// A chunk of events as read; x, y and p are checked by the windower (as in the other SDKs).
struct EventChunk {
  std::vector<int64_t> t, x, y, p;
  std::size_t size() const { return t.size(); }
};

// Reads an events.txt in chunks of at most chunk_events events, in file order; blank lines are
// skipped, anything else that is not `t x y p` raises std::invalid_argument naming file and line.
class EventFile {
 public:
  explicit EventFile(std::string path, std::size_t chunk_events = 100'000)
      : path_(std::move(path)), chunk_events_(chunk_events), in_(path_) {
    if (chunk_events < 1) throw std::invalid_argument("chunk_events: must be at least 1, got 0");
    if (!in_) throw std::invalid_argument(path_ + ": cannot open the file");
  }

  // The next chunk into `chunk` (cleared first); false at the end of the file.
  bool next(EventChunk& chunk) {
    chunk.t.clear(), chunk.x.clear(), chunk.y.clear(), chunk.p.clear();
    std::string line;
    while (chunk.size() < chunk_events_ && std::getline(in_, line)) {
      ++line_;
      std::string_view fields[4];
      const std::size_t count = split(line, fields);
      if (count == 0) continue;
      if (count != 4) fail("expected 4 columns (t x y p), got " + std::to_string(count));
      try {
        chunk.t.push_back(micros(fields[0]));
      } catch (const std::invalid_argument& err) {
        fail(err.what());
      }
      int64_t v[3];
      for (int i = 0; i < 3; ++i) {
        const std::string_view f = fields[i + 1];
        auto [end, ec] = std::from_chars(f.data(), f.data() + f.size(), v[i]);
        if (ec != std::errc{} || end != f.data() + f.size()) fail("x, y and p must be integers");
      }
      chunk.x.push_back(v[0]), chunk.y.push_back(v[1]), chunk.p.push_back(v[2]);
    }
    return chunk.size() > 0;
  }

 private:
  // The whitespace-separated fields of a line: the first four into out, the count of all.
  static std::size_t split(std::string_view line, std::string_view* out) {
    std::size_t count = 0, i = 0;
    const auto space = [&](std::size_t j) { return std::isspace(static_cast<unsigned char>(line[j])) != 0; };
    while (true) {
      while (i < line.size() && space(i)) ++i;
      if (i == line.size()) return count;
      const std::size_t start = i;
      while (i < line.size() && !space(i)) ++i;
      if (count < 4) out[count] = line.substr(start, i - start);
      ++count;
    }
  }
  [[noreturn]] void fail(const std::string& rule) const {
    throw std::invalid_argument(path_ + ":" + std::to_string(line_) + ": " + rule);
  }

  std::string path_;
  std::size_t chunk_events_;
  std::ifstream in_;
  std::size_t line_ = 0;
};

// The windows of an events.txt, one at a time, for a stream session:
// `client.stream(pepnet::file_windows("events.txt", info.num_points()))`.
inline WindowSource file_windows(const std::string& path, std::size_t n, std::size_t chunk_events = 100'000) {
  struct State {
    EventFile file;
    Windower windower;
    EventChunk chunk;
    std::deque<Window> ready;
  };
  auto state = std::make_shared<State>(State{EventFile(path, chunk_events), Windower(n), {}, {}});
  return [state]() -> std::optional<Window> {
    while (state->ready.empty()) {
      if (!state->file.next(state->chunk)) return std::nullopt;
      for (Window& w : state->windower.push(state->chunk.t, state->chunk.x, state->chunk.y, state->chunk.p))
        state->ready.push_back(std::move(w));
    }
    Window w = std::move(state->ready.front());
    state->ready.pop_front();
    return w;
  };
}

}  // namespace pepnet
