// Driven by tests/test_client_cpp.py (as the TypeScript driver by tests/test_client_resume.py):
// streams PEPNET_RESUME_COUNT windows (those of PEPNET_RESUME_WINDOWS, a JSON list of {t, x, y, p},
// over and over; seq i is window i % length) to PEPNET_RESUME_TARGETS (comma-separated, tried in
// turn) through a resumable session, and prints one JSON line per answer and one with the session's
// stats and the seqs pulled from the source at the end. The test kills and restarts servers while
// it reads the lines.
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <nlohmann/json.hpp>
#include <pepnet_client/client.hpp>
#include <sstream>

int main() {
  using nlohmann::json;
  std::vector<std::string> targets;
  std::stringstream list(std::getenv("PEPNET_RESUME_TARGETS"));
  for (std::string t; std::getline(list, t, ',');) targets.push_back(t);
  std::vector<pepnet::Window> windows;
  for (const json& w : json::parse(std::ifstream(std::getenv("PEPNET_RESUME_WINDOWS")))) {
    windows.push_back(pepnet::make_window(0, w["t"].get<std::vector<int64_t>>(), w["x"].get<std::vector<int64_t>>(),
                                          w["y"].get<std::vector<int64_t>>(), w["p"].get<std::vector<int64_t>>()));
  }
  const uint64_t count = std::stoull(std::getenv("PEPNET_RESUME_COUNT"));
  std::vector<uint64_t> pulled;
  pepnet::WindowSource source = [&]() -> std::optional<pepnet::Window> {
    if (pulled.size() == count) return std::nullopt;
    pepnet::Window w = windows[pulled.size() % windows.size()];
    w.seq = pulled.size();
    pulled.push_back(w.seq);
    return w;
  };
  pepnet::PoseClient client(targets[0]);
  pepnet::StreamOptions options;
  options.fallback_targets.assign(targets.begin() + 1, targets.end());
  options.window_timeout_s = 120;
  options.max_in_flight = 32;
  options.backoff.initial_s = 0.05;
  options.backoff.max_s = 0.5;
  pepnet::StreamSession session = client.stream(source, options);
  for (const pepnet::Answer& a : session) {
    json line;
    if (const auto* p = std::get_if<pepnet::Pose>(&a)) {
      json pose = json::array();
      for (double v : p->translation) pose.push_back(v);
      for (double v : p->quaternion) pose.push_back(v);
      for (double v : p->euler) pose.push_back(v);
      line = {{"seq", p->seq}, {"t", p->timestamp_us}, {"pose", pose}};
    } else {
      const auto& e = std::get<pepnet::PoseError>(a);
      line = {{"seq", e.seq.value_or(0)}, {"error", e.what()}, {"reason", e.reason}};
    }
    std::cout << line.dump() << std::endl;  // flushed: the test acts on each answer
  }
  const pepnet::StreamStats s = session.stats();
  const json stats = {{"pulled", s.pulled},   {"sent", s.sent},       {"resent", s.resent},
                      {"poses", s.poses},     {"refused", s.refused}, {"gave_up", s.gave_up},
                      {"dropped", s.dropped}, {"reconnects", s.reconnects}, {"max_buffered", s.max_buffered},
                      {"targets", s.targets}};
  std::cout << json{{"stats", stats}, {"pulled", pulled}}.dump() << std::endl;
}
