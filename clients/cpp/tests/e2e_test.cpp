// The client against a real `pepnet serve` started by tests/test_client_cpp.py, which passes
// PEPNET_TEST_GRPC (the server's target), PEPNET_TEST_WINDOWS (a JSON list of real windows,
// {t, x, y, p}) and PEPNET_TEST_EXPECTED (onnxruntime's [translation, quaternion, euler] for each,
// computed by Python on the same windows). Without them every test fails: nothing is skipped.
#include <gtest/gtest.h>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdlib>
#include <fstream>
#include <nlohmann/json.hpp>
#include <pepnet_client/client.hpp>
#include <string>
#include <thread>
#include <vector>

namespace {

using nlohmann::json;
using Clock = std::chrono::steady_clock;

std::string env(const char* name) {
  const char* v = std::getenv(name);
  if (!v) throw std::runtime_error(std::string(name) + ": not set (tests/test_client_cpp.py sets it)");
  return v;
}

json read_json(const std::string& path) {
  std::ifstream in(path);
  return json::parse(in);
}

std::vector<pepnet::Window> real_windows() {
  std::vector<pepnet::Window> out;
  for (const json& w : read_json(env("PEPNET_TEST_WINDOWS"))) {
    out.push_back(pepnet::make_window(out.size(), w["t"].get<std::vector<int64_t>>(),
                                      w["x"].get<std::vector<int64_t>>(), w["y"].get<std::vector<int64_t>>(),
                                      w["p"].get<std::vector<int64_t>>()));
  }
  return out;
}

void expect_pose(const pepnet::Pose& pose, const pepnet::Window& w, const json& expected) {
  EXPECT_EQ(pose.seq, w.seq);
  EXPECT_EQ(pose.timestamp_us, w.timestamp_us());
  std::vector<double> got(pose.translation.begin(), pose.translation.end());
  got.insert(got.end(), pose.quaternion.begin(), pose.quaternion.end());
  got.insert(got.end(), pose.euler.begin(), pose.euler.end());
  ASSERT_EQ(got.size(), expected.size());
  for (std::size_t i = 0; i < got.size(); ++i) EXPECT_NEAR(got[i], expected[i].get<double>(), 1e-5) << "value " << i;
}

// A source that yields copies of the windows, numbered from 0, and counts what was pulled.
pepnet::WindowSource repeating(const std::vector<pepnet::Window>& windows, std::size_t total,
                               std::shared_ptr<std::atomic<std::size_t>> pulled) {
  return [windows, total, pulled]() -> std::optional<pepnet::Window> {
    const std::size_t i = (*pulled)++;
    if (i >= total) return std::nullopt;
    pepnet::Window w = windows[i % windows.size()];
    w.seq = i;
    return w;
  };
}

// A client of the test's server; deadlines long enough for a server on a loaded machine.
pepnet::PoseClient served() {
  pepnet::ClientOptions options;
  options.timeout_s = 60;
  return pepnet::PoseClient(env("PEPNET_TEST_GRPC"), options);
}

const char* kNobody = "127.0.0.1:9";  // the discard port: nobody listens on loopback

TEST(Client, ModelInfoIsTheServedModel) {
  pepnet::PoseClient client = served();
  const pepnet::v1::ModelInfo info = client.model_info();
  EXPECT_EQ(info.num_points(), 1024u);
  EXPECT_EQ(info.sensor_width(), 240u);
  EXPECT_EQ(info.sensor_height(), 180u);
  EXPECT_EQ(info.variant(), "pepnet-tiny");
  EXPECT_EQ(info.sha256().size(), 64u);
}

TEST(Client, PredictGivesOnnxruntimesPoses) {
  const auto windows = real_windows();
  const json expected = read_json(env("PEPNET_TEST_EXPECTED"));
  pepnet::PoseClient client = served();
  const std::vector<pepnet::Window> batch(windows.begin(), windows.begin() + 4);  // within max_windows
  const auto poses = client.predict(batch);
  ASSERT_EQ(poses.size(), batch.size());
  for (std::size_t i = 0; i < poses.size(); ++i) expect_pose(poses[i], batch[i], expected[i]);
  EXPECT_TRUE(client.predict({}).empty());
}

TEST(Client, PredictRefusalCarriesTheServersFieldAndRule) {
  auto windows = real_windows();
  windows[0].y[0] = 180;  // the sensor is 180 rows high
  pepnet::PoseClient client = served();
  try {
    client.predict({windows[0]});
    FAIL() << "the server took y = 180";
  } catch (const pepnet::PoseError& err) {
    EXPECT_EQ(err.reason, "invalid_argument");
    EXPECT_EQ(err.field, "windows[0].y");
    EXPECT_EQ(err.grpc_code, 3);
    EXPECT_STREQ(err.what(), "windows[0].y: must be in [0, 180) (sensor height), got 180 at index 0");
  }
}

TEST(Client, AnUnreachableServerIsUnavailable) {
  pepnet::ClientOptions options;
  options.timeout_s = 2;
  pepnet::PoseClient client(kNobody, options);
  try {
    client.model_info();
    FAIL() << "an answer from nobody";
  } catch (const pepnet::PoseError& err) {
    EXPECT_EQ(err.reason, "unavailable");
  }
}

TEST(Stream, EveryWindowOnceInOrderWithOnnxruntimesPose) {
  const auto windows = real_windows();
  const json expected = read_json(env("PEPNET_TEST_EXPECTED"));
  pepnet::PoseClient client = served();
  pepnet::StreamSession session = client.stream(pepnet::windows_of(windows));
  std::size_t i = 0;
  for (const pepnet::Answer& answer : session) {
    ASSERT_LT(i, windows.size());
    ASSERT_TRUE(std::holds_alternative<pepnet::Pose>(answer)) << std::get<pepnet::PoseError>(answer).what();
    expect_pose(std::get<pepnet::Pose>(answer), windows[i], expected[i]);
    ++i;
  }
  EXPECT_EQ(i, windows.size());
  const pepnet::StreamStats stats = session.stats();
  EXPECT_EQ(stats.poses, windows.size());
  EXPECT_EQ(stats.pulled, windows.size());
  EXPECT_EQ(stats.reconnects, 0u);
}

TEST(Stream, RefusedWindowsKeepTheirPlaceAndAreNotRetried) {
  auto windows = real_windows();
  pepnet::Window bad = windows[0];
  std::fill(bad.x.begin(), bad.x.end(), 300);
  bad.seq = 7;
  windows[2].seq = 8;
  pepnet::PoseClient client = served();
  pepnet::StreamSession session = client.stream(pepnet::windows_of({windows[0], bad, windows[2]}));
  std::vector<pepnet::Answer> answers(session.begin(), session.end());
  ASSERT_EQ(answers.size(), 3u);
  EXPECT_TRUE(std::holds_alternative<pepnet::Pose>(answers[0]));
  ASSERT_TRUE(std::holds_alternative<pepnet::PoseError>(answers[1]));
  const auto& err = std::get<pepnet::PoseError>(answers[1]);
  EXPECT_EQ(err.seq, 7u);
  EXPECT_EQ(err.reason, "invalid_argument");
  EXPECT_EQ(err.field, "x");
  EXPECT_EQ(err.grpc_code, 3);
  EXPECT_EQ(std::get<pepnet::Pose>(answers[2]).seq, 8u);
  EXPECT_EQ(session.stats().refused, 1u);
  EXPECT_EQ(session.stats().reconnects, 0u);
}

TEST(Stream, BackpressurePullsLazilyAndBoundsTheBuffer) {
  const auto windows = real_windows();
  auto pulled = std::make_shared<std::atomic<std::size_t>>(0);
  pepnet::PoseClient client = served();
  pepnet::StreamOptions options;
  options.max_in_flight = 3;
  pepnet::StreamSession session = client.stream(repeating(windows, 40, pulled), options);
  std::size_t got = 0;
  while (auto answer = session.next()) {
    ASSERT_TRUE(std::holds_alternative<pepnet::Pose>(*answer));
    ++got;
    if (got == 20) {
      std::this_thread::sleep_for(std::chrono::milliseconds(300));  // a slow consumer pulls nothing meanwhile
      EXPECT_LE(pulled->load() - got, 3u);
    }
  }
  EXPECT_EQ(got, 40u);
  EXPECT_LE(session.stats().max_buffered, 3u);
}

TEST(Stream, AFilterSmoothsThePosesAsPoseFilterDoes) {
  const auto windows = real_windows();
  pepnet::PoseClient client = served();
  pepnet::StreamSession raw = client.stream(pepnet::windows_of(windows));
  pepnet::StreamOptions options;
  options.filter = pepnet::FilterParams{};
  pepnet::StreamSession smoothed = client.stream(pepnet::windows_of(windows), options);
  pepnet::PoseFilter f;
  bool moved = false;
  for (const pepnet::Answer& a : raw) {
    const pepnet::Pose want = f.apply(std::get<pepnet::Pose>(a));
    const std::optional<pepnet::Answer> b = smoothed.next();
    ASSERT_TRUE(b);
    const pepnet::Pose& got = std::get<pepnet::Pose>(*b);
    for (int i = 0; i < 3; ++i) EXPECT_NEAR(got.translation[i], want.translation[i], 1e-5);  // batches differ
    for (int i = 0; i < 4; ++i) EXPECT_NEAR(got.quaternion[i], want.quaternion[i], 1e-5);
    moved = moved || std::abs(got.translation[0] - std::get<pepnet::Pose>(a).translation[0]) > 1e-4;
  }
  EXPECT_TRUE(moved);
  EXPECT_FALSE(smoothed.next());
}

TEST(Stream, LatestPolicyDropsStaleWindowsAndCountsThem) {
  const auto windows = real_windows();
  const std::size_t total = 300;
  auto i = std::make_shared<std::size_t>(0);
  pepnet::WindowSource camera = [&windows, total, i]() -> std::optional<pepnet::Window> {
    if (*i == total) return std::nullopt;
    std::this_thread::sleep_for(std::chrono::microseconds(500));  // far faster than the server answers
    pepnet::Window w = windows[*i % windows.size()];
    w.seq = (*i)++;
    return w;
  };
  pepnet::PoseClient client = served();
  pepnet::StreamOptions options;
  options.policy = pepnet::Policy::latest;
  options.max_in_flight = 2;
  pepnet::StreamSession session = client.stream(camera, options);
  std::vector<uint64_t> seqs;
  for (const pepnet::Answer& a : session) seqs.push_back(std::get<pepnet::Pose>(a).seq);
  const auto stats = session.stats();
  EXPECT_GT(stats.dropped, 0u);
  EXPECT_EQ(seqs.size() + stats.dropped, total);
  EXPECT_EQ(stats.pulled, total);  // every window taken from the source, dropped ones too
  EXPECT_TRUE(std::is_sorted(seqs.begin(), seqs.end()));
  EXPECT_EQ(std::adjacent_find(seqs.begin(), seqs.end()), seqs.end());
  EXPECT_EQ(seqs.back(), total - 1);  // the newest window is never dropped
}

TEST(Stream, WindowsGivenUpAfterTheirDeadlineAreReportedBySeq) {
  const auto windows = real_windows();
  pepnet::PoseClient client(kNobody);
  pepnet::StreamOptions options;
  options.window_timeout_s = 0.5;
  options.max_in_flight = 8;
  options.backoff.max_s = 0.1;  // a dead server is retried quickly: the bound below times the give-ups
  const std::vector<pepnet::Window> five(windows.begin(), windows.begin() + 5);
  const auto start = Clock::now();
  pepnet::StreamSession session = client.stream(pepnet::windows_of(five), options);
  std::vector<pepnet::Answer> answers(session.begin(), session.end());
  EXPECT_LT(Clock::now() - start, std::chrono::seconds(30));  // no hang (about 3 s here)
  ASSERT_EQ(answers.size(), 5u);
  for (std::size_t i = 0; i < answers.size(); ++i) {
    const auto& err = std::get<pepnet::PoseError>(answers[i]);
    EXPECT_EQ(err.reason, "gave_up");
    EXPECT_EQ(err.seq, five[i].seq);
  }
  const auto stats = session.stats();  // a connection that never came up got at most one window
  EXPECT_LE(stats.sent, stats.targets.size());
  EXPECT_EQ(stats.pulled, 5u);
  EXPECT_EQ(stats.gave_up, 5u);
}

TEST(Stream, StreamDeadlineAndMaxFailures) {
  const auto windows = real_windows();
  const std::vector<pepnet::Window> three(windows.begin(), windows.begin() + 3);
  pepnet::PoseClient client(kNobody);
  pepnet::StreamOptions options;
  options.window_timeout_s = pepnet::kNever;
  options.timeout_s = 0.8;
  pepnet::StreamSession session = client.stream(pepnet::windows_of(three), options);
  std::vector<uint64_t> gave_up;
  try {
    while (auto a = session.next()) {
      EXPECT_EQ(std::get<pepnet::PoseError>(*a).reason, "gave_up");
      gave_up.push_back(*std::get<pepnet::PoseError>(*a).seq);
    }
    FAIL() << "the stream's deadline passed without an error";
  } catch (const pepnet::PoseError& err) {
    EXPECT_EQ(err.reason, "deadline_exceeded");
  }
  // the windows pulled before the deadline, given up in order (a call to nobody may end before all are)
  const std::vector<uint64_t> first = {0, 1, 2};
  EXPECT_LE(gave_up.size(), 3u);
  EXPECT_TRUE(std::equal(gave_up.begin(), gave_up.end(), first.begin()));
  options.timeout_s = pepnet::kNever;
  options.max_failures = 3;
  pepnet::StreamSession again = client.stream(pepnet::windows_of(three), options);
  try {
    while (again.next()) {
    }
    FAIL() << "no error after 3 failed connections";
  } catch (const pepnet::PoseError& err) {
    EXPECT_EQ(err.reason, "unavailable");
    EXPECT_NE(std::string(err.what()).find("3 connections failed in a row"), std::string::npos) << err.what();
  }
}

struct CameraUnplugged : std::runtime_error {
  using std::runtime_error::runtime_error;
  int device = 3;
};

TEST(Stream, TheSourcesExceptionComesThroughUnchangedAfterTheAnswers) {
  const auto windows = real_windows();
  auto i = std::make_shared<std::size_t>(0);
  pepnet::WindowSource source = [&windows, i]() -> std::optional<pepnet::Window> {
    if (*i == 4) throw CameraUnplugged("usb: device 3 went away");
    return windows[(*i)++];
  };
  pepnet::PoseClient client = served();
  pepnet::StreamSession session = client.stream(source);
  std::vector<uint64_t> seqs;
  try {
    while (auto a = session.next()) seqs.push_back(std::get<pepnet::Pose>(*a).seq);
    FAIL() << "the source's exception was lost";
  } catch (const CameraUnplugged& err) {
    EXPECT_EQ(err.device, 3);
    EXPECT_STREQ(err.what(), "usb: device 3 went away");
  }
  EXPECT_EQ(seqs, (std::vector<uint64_t>{0, 1, 2, 3}));  // what was taken was still answered
}

TEST(Stream, LeavingEarlyCancelsAtOnce) {
  const auto windows = real_windows();
  auto pulled = std::make_shared<std::atomic<std::size_t>>(0);
  pepnet::PoseClient client = served();
  Clock::duration closing{};
  pepnet::StreamOptions options;
  options.window_timeout_s = pepnet::kNever;  // however slow the loaded server is
  options.max_in_flight = 4;
  {
    pepnet::StreamSession session = client.stream(repeating(windows, SIZE_MAX, pulled), options);
    int n = 0;
    for (const pepnet::Answer& a : session) {
      ASSERT_TRUE(std::holds_alternative<pepnet::Pose>(a));
      if (++n == 3) break;
    }
    const auto start = Clock::now();
    session.close();
    closing = Clock::now() - start;
  }
  EXPECT_LT(closing, std::chrono::seconds(1));
  const std::size_t after_close = pulled->load();
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  EXPECT_EQ(pulled->load(), after_close);  // nothing pulls the source any more
}

TEST(Stream, SessionChecksItsOptions) {
  pepnet::StreamOptions options;
  options.max_in_flight = 0;
  try {
    pepnet::StreamSession(pepnet::windows_of({}), pepnet::Connection{{"127.0.0.1:1"}, {}, nullptr}, options);
    FAIL() << "max_in_flight 0 taken";
  } catch (const std::invalid_argument& err) {
    EXPECT_STREQ(err.what(), "max_in_flight: must be at least 1, got 0");
  }
}

}  // namespace
