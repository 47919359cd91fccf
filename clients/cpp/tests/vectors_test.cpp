// The windower, sampling, encoding, input checks and reader against the shared vectors
// (clients/vectors, written by generate.py from pepnet/events.py): every stream pushed in every
// chunk size and schedule must give exactly the vectors' windows, bytes, points and refusals.
#include <gtest/gtest.h>

#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <pepnet_client/client.hpp>
#include <pepnet_client/events_file.hpp>
#include <pepnet_client/windower.hpp>
#include <sstream>
#include <string>
#include <vector>

namespace {

using nlohmann::json;

json load(const std::string& name) {
  std::ifstream in(std::string(PEPNET_VECTORS) + "/" + name);
  return json::parse(in);
}

std::string hex(const std::string& bytes) {
  static const char* digits = "0123456789abcdef";
  std::string out;
  for (unsigned char c : bytes) out += {digits[c >> 4], digits[c & 15]};
  return out;
}

struct Events {
  std::vector<int64_t> t;
  std::vector<uint16_t> x, y;
  std::vector<uint8_t> p;
  bool with_p = false;
};

Events events_of(const json& e) {
  Events ev{e["t"].get<std::vector<int64_t>>(), e["x"].get<std::vector<uint16_t>>(),
            e["y"].get<std::vector<uint16_t>>(), {}, e.contains("p")};
  if (ev.with_p) ev.p = e["p"].get<std::vector<uint8_t>>();
  return ev;
}

template <class V>
std::vector<V> part(const std::vector<V>& v, std::size_t a, std::size_t b) {
  return {v.begin() + a, v.begin() + b};
}

// The stream pushed in chunks of the given sizes (the last chunk takes the rest); the windows.
std::vector<pepnet::Window> push_all(pepnet::Windower& w, const Events& ev, const std::vector<std::size_t>& sizes) {
  std::vector<pepnet::Window> out;
  std::size_t at = 0;
  for (std::size_t size : sizes) {
    const std::size_t b = std::min(at + size, ev.t.size());
    auto got = ev.with_p ? w.push(part(ev.t, at, b), part(ev.x, at, b), part(ev.y, at, b), part(ev.p, at, b))
                         : w.push(part(ev.t, at, b), part(ev.x, at, b), part(ev.y, at, b));
    for (auto& g : got) out.push_back(std::move(g));
    at = b;
  }
  return out;
}

// Every chunk size and schedule of a case: a list of chunk-size lists.
std::vector<std::vector<std::size_t>> schedules(const json& c, std::size_t m) {
  std::vector<std::vector<std::size_t>> out;
  for (const json& chunk : c["chunks"]) {
    const std::size_t size = chunk.is_string() ? std::max<std::size_t>(m, 1) : chunk.get<std::size_t>();
    out.emplace_back((m + size - 1) / size + 1, size);  // one more (empty) push at the end
  }
  for (const json& s : c["schedules"]) out.push_back(s.get<std::vector<std::size_t>>());
  return out;
}

void expect_window(const pepnet::Window& w, const json& v, const Events& ev, std::size_t n, const std::string& where) {
  const std::size_t a = v["start"], b = v["stop"];
  EXPECT_EQ(w.seq, v["seq"].get<uint64_t>()) << where;
  EXPECT_EQ(w.t, part(ev.t, a, b)) << where;
  EXPECT_EQ(w.x, part(ev.x, a, b)) << where;
  EXPECT_EQ(w.y, part(ev.y, a, b)) << where;
  EXPECT_EQ(w.p, ev.with_p ? part(ev.p, a, b) : std::vector<uint8_t>{}) << where;
  EXPECT_EQ(w.timestamp_us(), v["timestamp_us"].get<int64_t>()) << where;
  EXPECT_EQ(pepnet::sample_indices(w.size(), n), v["sample_indices"].get<std::vector<int64_t>>()) << where;
  const std::vector<float> points = pepnet::relative_points(w, n);
  std::vector<double> expected;
  for (const json& row : v["relative_points"])
    for (const json& value : row) expected.push_back(value.get<double>());
  ASSERT_EQ(points.size(), expected.size()) << where;
  for (std::size_t i = 0; i < points.size(); ++i) {
    ASSERT_EQ(static_cast<double>(points[i]), expected[i]) << where << " point value " << i;  // exact
  }
  const pepnet::v1::EventWindow m = pepnet::encode(w);
  EXPECT_EQ(hex(m.t()), v["encoded_hex"]["t"].get<std::string>()) << where;
  EXPECT_EQ(hex(m.x()), v["encoded_hex"]["x"].get<std::string>()) << where;
  EXPECT_EQ(hex(m.y()), v["encoded_hex"]["y"].get<std::string>()) << where;
  EXPECT_EQ(hex(m.p()), v["encoded_hex"].value("p", "")) << where;
  EXPECT_EQ(hex(m.SerializeAsString()), v["message_hex"].get<std::string>()) << where;
}

TEST(Vectors, EveryStreamInEveryChunkSizeAndSchedule) {
  const json cases = load("windows.json")["cases"];
  ASSERT_GE(cases.size(), 16u);
  std::size_t checked = 0;
  for (const json& c : cases) {
    const Events ev = events_of(c["events"]);
    const std::size_t n = c["n"];
    for (const auto& sizes : schedules(c, ev.t.size())) {
      pepnet::Windower windower(n, c["first_seq"].get<uint64_t>());
      const auto windows = push_all(windower, ev, sizes);
      const std::string where = c["name"].get<std::string>() + " pushed in " + std::to_string(sizes.size()) + " chunks";
      ASSERT_EQ(windows.size(), c["windows"].size()) << where;
      for (std::size_t i = 0; i < windows.size(); ++i) expect_window(windows[i], c["windows"][i], ev, n, where);
      EXPECT_EQ(windower.pending(), c["tail"].get<std::size_t>()) << where;
      checked += windows.size();
    }
  }
  EXPECT_GT(checked, 1000u);
}

TEST(Vectors, OtherArithmeticTypesGiveTheSameWindows) {
  const json cases = load("windows.json")["cases"];
  const json& c = *std::find_if(cases.begin(), cases.end(), [](const json& c) { return c["name"] == "ijrr-poster-200"; });
  const Events ev = events_of(c["events"]);
  // whole microseconds as doubles, coordinates and polarities as int
  const std::vector<double> t(ev.t.begin(), ev.t.end());
  const std::vector<int> x(ev.x.begin(), ev.x.end()), y(ev.y.begin(), ev.y.end()), p(ev.p.begin(), ev.p.end());
  pepnet::Windower windower(c["n"].get<std::size_t>());
  const auto windows = windower.push(t, x, y, p);
  ASSERT_EQ(windows.size(), c["windows"].size());
  for (std::size_t i = 0; i < windows.size(); ++i) expect_window(windows[i], c["windows"][i], ev, c["n"], "as doubles");
}

TEST(Vectors, SampleIndices) {
  const json cases = load("sampling.json")["cases"];
  ASSERT_GT(cases.size(), 5u);
  for (const json& c : cases) {
    EXPECT_EQ(pepnet::sample_indices(c["m"], c["n"]), c["indices"].get<std::vector<int64_t>>())
        << "m " << c["m"] << " n " << c["n"];
  }
}

// A column of JSON numbers: integers as int64 (the usual path), anything else as double.
template <class F>
void with_column(const json& values, F&& f) {
  const bool integral = std::all_of(values.begin(), values.end(), [](const json& v) { return v.is_number_integer(); });
  if (integral) {
    f(values.get<std::vector<int64_t>>());
  } else {
    f(values.get<std::vector<double>>());
  }
}

std::string refusal(const json& c) {
  pepnet::Windower windower(c["n"].get<std::size_t>());
  std::size_t pending = 0;  // before the chunk that is refused
  try {
    for (const json& chunk : c["chunks"]) {
      pending = windower.pending();
      with_column(chunk["t"], [&](const auto& t) {
        with_column(chunk["x"], [&](const auto& x) {
          with_column(chunk["y"], [&](const auto& y) {
            if (chunk.contains("p")) {
              with_column(chunk["p"], [&](const auto& p) { windower.push(t, x, y, p); });
            } else {
              windower.push(t, x, y);
            }
          });
        });
      });
    }
  } catch (const std::invalid_argument& err) {
    EXPECT_EQ(windower.pending(), pending) << "a refused chunk changes nothing";
    return err.what();
  }
  return "(accepted)";
}

TEST(Checks, RefusalsWithTheMessagesOfEverySdk) {
  const json cases = load("refusals.json")["cases"];
  ASSERT_GE(cases.size(), 9u);
  for (const json& c : cases) EXPECT_EQ(refusal(c), c["error"].get<std::string>()) << c["name"];
}

TEST(Checks, ValuesTheOtherSdksRefuseToo) {
  pepnet::Windower w(4);
  const std::vector<double> nan_t = {1, std::nan(""), 3};
  const std::vector<uint16_t> xy = {0, 1, 2};
  EXPECT_THROW(w.push(nan_t, xy, xy), std::invalid_argument);
  const std::vector<uint64_t> huge = {0, 1, uint64_t{1} << 63};
  EXPECT_THROW(w.push(huge, xy, xy), std::invalid_argument);
  EXPECT_THROW(pepnet::Windower(0), std::invalid_argument);
  const std::vector<int64_t> two = {5, 6};
  EXPECT_THROW(pepnet::make_window(3, two, xy, xy), std::invalid_argument);  // lengths differ
}

// The windower checks int64 t in the windows it copies it to: a chunk refused for a t far into it,
// after windows were cut from it, must leave the windower as it was, and the message must still
// follow the order t, x, y, p.
TEST(Checks, ARefusedChunkThatCompletesWindowsChangesNothing) {
  const std::size_t n = 4, count = 23;  // a tail of 3, then a chunk of 20: 4 windows and a tail of 3
  std::vector<int64_t> t(count);
  std::vector<uint16_t> x(count), y(count);
  for (std::size_t i = 0; i < count; ++i) t[i] = 10 * i, x[i] = i, y[i] = 2 * i;
  std::vector<int64_t> bad_t = part(t, 3, count);
  bad_t[17] = pepnet::kMaxT + 1;  // in the tail after the 4 windows
  std::vector<int64_t> bad_x(x.begin() + 3, x.end());
  bad_x[2] = -1;
  pepnet::Windower windower(n, 7);
  ASSERT_TRUE(windower.push(part(t, 0, 3), part(x, 0, 3), part(y, 0, 3)).empty());
  const auto refusal = [&](const auto& chunk_x) -> std::string {
    try {
      windower.push(bad_t, chunk_x, part(y, 3, count));
    } catch (const std::invalid_argument& err) {
      return err.what();
    }
    return "(accepted)";
  };
  const std::string t_rule =
      "t: must hold integers in [-9007199254740991, 9007199254740991], got 9007199254740992 at index 17";
  EXPECT_EQ(refusal(part(x, 3, count)), t_rule);
  EXPECT_EQ(refusal(bad_x), t_rule) << "with x wrong too, t is named";
  EXPECT_EQ(windower.pending(), 3u);
  EXPECT_EQ(windower.next_seq(), 7u);
  const auto windows = windower.push(part(t, 3, count), part(x, 3, count), part(y, 3, count));
  ASSERT_EQ(windows.size(), 4u);
  for (std::size_t w = 0; w < windows.size(); ++w) {
    EXPECT_EQ(windows[w].seq, 7 + w);
    EXPECT_EQ(windows[w].t, part(t, w * (n + 1), (w + 1) * (n + 1)));
    EXPECT_EQ(windows[w].x, part(x, w * (n + 1), (w + 1) * (n + 1)));
    EXPECT_EQ(windows[w].y, part(y, w * (n + 1), (w + 1) * (n + 1)));
    EXPECT_FALSE(windows[w].has_polarity());
  }
  EXPECT_EQ(windower.pending(), 3u);
}

TEST(Sampling, RefusesASizeTheWindowCannotGive) {
  const std::vector<int64_t> t = {1, 2, 3};
  const std::vector<uint16_t> xy = {0, 1, 2};
  const pepnet::Window w = pepnet::make_window(0, t, xy, xy);
  try {
    pepnet::relative_points(w, 4);
    FAIL() << "sampled 3 events to 4";
  } catch (const std::invalid_argument& err) {
    EXPECT_STREQ(err.what(), "n: must be in [1, 3] for a window of 3 events, got 4");
  }
}

TEST(Reader, MicrosecondsAsWritten) {
  const json cases = load("reader.json")["cases"];
  ASSERT_GT(cases.size(), 10u);
  for (const json& c : cases) {
    EXPECT_EQ(pepnet::micros(c["text"].get<std::string>()), c["us"].get<int64_t>()) << c["text"];
  }
  for (const char* bad : {"", "1e3", "-1", "1.2.3", " 1", "abc", "99999999999"}) {
    EXPECT_THROW(pepnet::micros(bad), std::invalid_argument) << bad;
  }
}

TEST(Reader, AFixtureFileGivesTheVectorsEvents) {
  const json cases = load("windows.json")["cases"];
  const json& c = *std::find_if(cases.begin(), cases.end(), [](const json& c) { return c["name"] == "ijrr-3N+5"; });
  pepnet::EventFile file(std::string(PEPNET_FIXTURES) + "/shapes_rotation/events.txt", 29);
  pepnet::EventChunk chunk;
  ASSERT_TRUE(file.next(chunk));
  EXPECT_EQ(chunk.t, c["events"]["t"].get<std::vector<int64_t>>());
  EXPECT_EQ(chunk.x, c["events"]["x"].get<std::vector<int64_t>>());
  EXPECT_EQ(chunk.y, c["events"]["y"].get<std::vector<int64_t>>());
  EXPECT_EQ(chunk.p, c["events"]["p"].get<std::vector<int64_t>>());
}

std::string written(const std::string& text) {
  const std::string path = testing::TempDir() + "pepnet_events_" + std::to_string(std::hash<std::string>{}(text));
  std::ofstream(path) << text;
  return path;
}

TEST(Reader, SkipsBlankLinesAndNamesFileAndLine) {
  const std::string path = written("1.0000005 1 2 1\n\n   \n2.5 3 4 0\n");
  pepnet::EventFile file(path, 10);
  pepnet::EventChunk chunk;
  ASSERT_TRUE(file.next(chunk));
  EXPECT_EQ(chunk.t, (std::vector<int64_t>{1000001, 2500000}));
  EXPECT_EQ(chunk.y, (std::vector<int64_t>{2, 4}));
  EXPECT_FALSE(file.next(chunk));
  const std::pair<std::string, std::string> bad[] = {
      {"1.0 1 2 1\n1.0 1 2\n", ":2: expected 4 columns (t x y p), got 3"},
      {"1.0 1 2 1\n\nx 1 2 1\n", ":3: not a number of seconds: \"x\""},
      {"1.0 1 2.5 1\n", ":1: x, y and p must be integers"},
  };
  for (const auto& [text, rule] : bad) {
    const std::string p = written(text);
    pepnet::EventFile f(p, 10);
    try {
      f.next(chunk);
      ADD_FAILURE() << "read " << text;
    } catch (const std::invalid_argument& err) {
      EXPECT_EQ(err.what(), p + rule);
    }
  }
}

TEST(Reader, FileWindowsAreTheWindowersWindows) {
  const std::string path = std::string(PEPNET_FIXTURES) + "/shapes_rotation/events.txt";
  pepnet::WindowSource source = pepnet::file_windows(path, 1024, 777);  // chunks unaligned with windows
  pepnet::EventFile file(path, 1'000'000);
  pepnet::EventChunk all;
  ASSERT_TRUE(file.next(all));
  pepnet::Windower windower(1024);
  const auto expected = windower.push(all.t, all.x, all.y, all.p);
  ASSERT_GT(expected.size(), 2u);
  for (const pepnet::Window& e : expected) {
    const std::optional<pepnet::Window> w = source();
    ASSERT_TRUE(w);
    EXPECT_EQ(w->seq, e.seq);
    EXPECT_EQ(w->t, e.t);
    EXPECT_EQ(w->x, e.x);
  }
  EXPECT_FALSE(source());
}

}  // namespace
