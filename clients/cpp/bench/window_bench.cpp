// The C++ SDK's part of bench/bench_windowing.py: how fast the windower cuts a recorded stream.
//
//   pepnet_window_bench EVENTS_BIN CHUNK N [REPEATS]
//
// EVENTS_BIN holds M events as four little-endian arrays one after the other, no header:
// t int64[M] (microseconds), x uint16[M], y uint16[M], p uint8[M]; M = file size / 13. In numpy:
//   np.concatenate([np.asarray(a, d).view(np.uint8) for a, d in
//                   ((t, "<i8"), (x, "<u2"), (y, "<u2"), (p, "u1"))]).tofile(path)
// The stream is pushed through a fresh pepnet::Windower(N) in chunks of CHUNK events (the last
// chunk may be shorter). Each repeat measures, in this order: a plain copy of the same bytes, chunk
// by chunk, into one reused buffer (the baseline: memcpy speed), push alone (the windows are dropped),
// push + sampling every window to N points (pepnet::relative_points into one reused buffer), and
// encoding every window to the wire's EventWindow (pepnet::encode). The best of REPEATS (default 3)
// of each is printed as one JSON line:
//   {"events": M, "chunk": CHUNK, "n": N, "windows": W, "repeats": R, "copy_meps": ..., "push_meps": ...,
//    "push_and_sample_meps": ..., "encode_us_per_window": ..., "checksum": ...,
//    "cpu": {"copy_meps": ..., "push_meps": ..., "push_and_sample_meps": ..., "encode_us_per_window": ...}}
// meps: million events per second; checksum: the sum of every window's last sampled t (us since its
// first event), the same in every SDK for the same stream. "cpu" holds the same measures in the
// thread's CPU time: equal to the wall clock on an idle machine, and on a shared one (where other
// processes hold the cores) the honest measure of the work done.
#include <pepnet_client/client.hpp>
#include <pepnet_client/windower.hpp>

#include <time.h>

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <string>
#include <vector>

namespace {

using Clock = std::chrono::steady_clock;

double cpu_now() {
  timespec ts;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts);
  return ts.tv_sec + ts.tv_nsec * 1e-9;
}

// Seconds on the wall clock and on the thread's CPU clock; best() keeps the smallest of each.
struct Seconds {
  double wall = 1e300, cpu = 1e300;
  void best(const Seconds& o) { wall = std::min(wall, o.wall), cpu = std::min(cpu, o.cpu); }
};
struct Stopwatch {
  Clock::time_point wall = Clock::now();
  double cpu = cpu_now();
  Seconds elapsed() const { return {std::chrono::duration<double>(Clock::now() - wall).count(), cpu_now() - cpu}; }
};

struct Stream {
  std::vector<int64_t> t;
  std::vector<uint16_t> x, y;
  std::vector<uint8_t> p;
};

Stream load(const char* path) {
  std::ifstream in(path, std::ios::binary | std::ios::ate);
  if (!in) throw std::runtime_error(std::string(path) + ": cannot open the file");
  const auto bytes = static_cast<std::size_t>(in.tellg());
  if (bytes % 13 != 0) throw std::runtime_error(std::string(path) + ": size is not a multiple of 13 bytes");
  const std::size_t m = bytes / 13;
  Stream s{std::vector<int64_t>(m), std::vector<uint16_t>(m), std::vector<uint16_t>(m), std::vector<uint8_t>(m)};
  in.seekg(0);  // the host is little-endian, as the wire (checked in main)
  in.read(reinterpret_cast<char*>(s.t.data()), 8 * m);
  in.read(reinterpret_cast<char*>(s.x.data()), 2 * m);
  in.read(reinterpret_cast<char*>(s.y.data()), 2 * m);
  in.read(reinterpret_cast<char*>(s.p.data()), m);
  return s;
}

// Pushes the stream in chunks; on_window(w) for every window. The seconds it took.
template <class F>
Seconds run(const Stream& s, std::size_t chunk, std::size_t n, F&& on_window) {
  const Stopwatch clock;
  pepnet::Windower windower(n);
  const std::size_t m = s.t.size();
  for (std::size_t at = 0; at < m; at += chunk) {
    const std::size_t k = std::min(chunk, m - at);
    for (const pepnet::Window& w : windower.push(pepnet::view(s.t.data() + at, k), pepnet::view(s.x.data() + at, k),
                                                 pepnet::view(s.y.data() + at, k), pepnet::view(s.p.data() + at, k)))
      on_window(w);
  }
  return clock.elapsed();
}

// The baseline: the chunks' bytes copied into one buffer of a chunk's size. The seconds it took.
Seconds copy(const Stream& s, std::size_t chunk) {
  std::vector<char> buf(13 * chunk);
  const Stopwatch clock;
  const std::size_t m = s.t.size();
  for (std::size_t at = 0; at < m; at += chunk) {
    const std::size_t k = std::min(chunk, m - at);
    std::memcpy(buf.data(), s.t.data() + at, 8 * k);
    std::memcpy(buf.data() + 8 * k, s.x.data() + at, 2 * k);
    std::memcpy(buf.data() + 10 * k, s.y.data() + at, 2 * k);
    std::memcpy(buf.data() + 12 * k, s.p.data() + at, k);
    asm volatile("" : : "r"(buf.data()) : "memory");  // the copies count
  }
  return clock.elapsed();
}

}  // namespace

int main(int argc, char** argv) {
#if !(defined(__BYTE_ORDER__) && __BYTE_ORDER__ == __ORDER_LITTLE_ENDIAN__)
  std::cerr << "pepnet_window_bench reads little-endian arrays in place: a little-endian host only\n";
  return 2;
#endif
  if (argc < 4 || argc > 5) {
    std::cerr << "usage: " << argv[0] << " EVENTS_BIN CHUNK N [REPEATS]\n";
    return 2;
  }
  try {
    const Stream s = load(argv[1]);
    const std::size_t chunk = std::stoul(argv[2]), n = std::stoul(argv[3]);
    const int repeats = argc == 5 ? std::stoi(argv[4]) : 3;
    if (chunk < 1 || n < 1 || repeats < 1) throw std::invalid_argument("CHUNK, N and REPEATS must be at least 1");
    std::vector<float> points(3 * n);
    Seconds copied, push, sample, encode;
    double checksum = 0;
    std::size_t windows = 0, bytes = 0;
    for (int r = 0; r < repeats; ++r) {
      copied.best(copy(s, chunk));
      windows = 0;
      push.best(run(s, chunk, n, [&](const pepnet::Window&) { ++windows; }));
      checksum = 0;
      sample.best(run(s, chunk, n, [&](const pepnet::Window& w) {
        pepnet::relative_points(w, n, points.data());
        checksum += points[3 * n - 1];
      }));
      // encoding alone: the windows are cut first, outside the clock
      std::vector<pepnet::Window> all;
      run(s, chunk, n, [&](const pepnet::Window& w) { all.push_back(w); });
      const Stopwatch clock;
      for (const pepnet::Window& w : all) bytes += pepnet::encode(w).t().size();
      encode.best(clock.elapsed());
    }
    const double m = static_cast<double>(s.t.size()) / 1e6, per_window = windows ? 1e6 / windows : 0.0;
    std::printf(
        "{\"events\": %zu, \"chunk\": %zu, \"n\": %zu, \"windows\": %zu, \"repeats\": %d, \"copy_meps\": %.1f, "
        "\"push_meps\": %.1f, \"push_and_sample_meps\": %.1f, \"encode_us_per_window\": %.3f, \"checksum\": %.17g, "
        "\"cpu\": {\"copy_meps\": %.1f, \"push_meps\": %.1f, \"push_and_sample_meps\": %.1f, "
        "\"encode_us_per_window\": %.3f}}\n",
        s.t.size(), chunk, n, windows, repeats, m / copied.wall, m / push.wall, m / sample.wall, encode.wall * per_window,
        checksum, m / copied.cpu, m / push.cpu, m / sample.cpu, encode.cpu * per_window);
    return bytes == 0 && windows > 0 ? 1 : 0;  // `bytes` keeps the encoding from being optimised away
  } catch (const std::exception& err) {
    std::cerr << "error: " << err.what() << "\n";
    return 1;
  }
}
