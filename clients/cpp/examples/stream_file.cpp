// Streams an IJRR / RPG events.txt to a pose server and prints one line per window:
//   stream_file EVENTS_TXT HOST:PORT [FALLBACK_HOST:PORT ...]
// `seq timestamp_us tx ty tz qx qy qz qw` for a pose, `window SEQ REASON: MESSAGE` for a window
// without one (refused by the server, or given up), and the session's counts on stderr at the end.
#include <pepnet_client/client.hpp>
#include <pepnet_client/events_file.hpp>

#include <cstdio>
#include <exception>
#include <iostream>

int main(int argc, char** argv) {
  if (argc < 3) {
    std::cerr << "usage: " << argv[0] << " EVENTS_TXT HOST:PORT [FALLBACK_HOST:PORT ...]\n";
    return 2;
  }
  try {
    pepnet::ClientOptions options;
    options.timeout_s = 30;
    pepnet::PoseClient client(argv[2], options);
    const uint32_t n = client.model_info().num_points();  // the served N; windows hold N + 1 events
    pepnet::StreamOptions stream;
    for (int i = 3; i < argc; ++i) stream.fallback_targets.push_back(argv[i]);
    pepnet::StreamSession session = client.stream(pepnet::file_windows(argv[1], n), stream);
    for (const pepnet::Answer& answer : session) {
      if (const auto* pose = std::get_if<pepnet::Pose>(&answer)) {
        const auto& t = pose->translation;
        const auto& q = pose->quaternion;
        std::printf("%llu %lld %.9g %.9g %.9g %.9g %.9g %.9g %.9g\n", static_cast<unsigned long long>(pose->seq),
                    static_cast<long long>(pose->timestamp_us), t[0], t[1], t[2], q[0], q[1], q[2], q[3]);
      } else {
        const auto& err = std::get<pepnet::PoseError>(answer);
        std::printf("window %llu %s: %s\n", static_cast<unsigned long long>(err.seq.value_or(0)), err.reason.c_str(),
                    err.what());
      }
    }
    const pepnet::StreamStats s = session.stats();
    std::cerr << "windows " << s.pulled << ", poses " << s.poses << ", refused " << s.refused << ", given up "
              << s.gave_up << ", reconnects " << s.reconnects << "\n";
  } catch (const pepnet::PoseError& err) {
    std::cerr << "error (" << err.reason << "): " << err.what() << "\n";
    return 1;
  } catch (const std::exception& err) {
    std::cerr << "error: " << err.what() << "\n";
    return 1;
  }
}
