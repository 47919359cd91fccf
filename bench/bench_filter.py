"""What the pose filter adds per pose: its compute in every SDK, and its lag behind a moving camera.

Compute: one stream of --poses poses (a noisy path at about 1 m/s and 1.6 rad/s, 1.5 ms apart, the
model's noise of 9 mm and 0.67 deg per axis) goes through each SDK's PoseFilter.update, against a
baseline in the same process that runs the same loop over the same poses without the filter (it
reads the pose and keeps it). Python: pepnet_client.PoseFilter (the SDK) and pepnet.filter.PoseFilter
(the numpy reference, which the server's `pepnet-filter: one-euro` stream option runs), and the
SDK's `apply(Pose)`, which also sets the Euler angles; TypeScript: PoseFilter.update from the built
SDK; C++: pepnet::PoseFilter::update (the header, compiled here with -O2). Each prints microseconds
per pose of CPU time, the median of --repeats runs with the baseline and the filter interleaved,
the difference (what the filter adds) and the ratio to the baseline.

Lag: a filter smooths by averaging, so on a camera moving at constant speed v its output trails the
truth by v times a delay; one-euro raises its cutoff with the speed to shorten that delay. The
delay is measured on noiseless ramps (translation at v m/s, rotation at v rad/s) from the filter's
steady output: the distance behind divided by v.

    python bench/bench_filter.py [--poses 20000] [--repeats 5]

The TypeScript row needs node and the built SDK (`make clients-setup`), the C++ row g++.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pepnet import filter as reference

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "clients" / "python" / "src"))  # the SDK is its own distribution

from pepnet_client import Pose, PoseFilter  # noqa: E402

TS_SDK = ROOT / "clients" / "typescript" / "dist" / "src" / "index.js"
DT_US = 1500

NODE_BENCH = r"""
const { PoseFilter } = require(process.env.SDK);
const [t, x, q] = JSON.parse(require("node:fs").readFileSync(process.env.POSES, "utf8"));
const repeats = Number(process.env.REPEATS);
const cpu = (fn) => {
  const a = process.cpuUsage();
  fn();
  const d = process.cpuUsage(a);
  return d.user + d.system;
};
let sink = 0;
const baseline = () => { for (let i = 0; i < t.length; i++) sink += x[i][0] + q[i][3]; };
const filtered = () => {
  const f = new PoseFilter();
  for (let i = 0; i < t.length; i++) {
    const [a, b] = f.update(t[i], x[i], q[i]);
    sink += a[0] + b[3];
  }
};
baseline(); filtered();  // warm up the JIT
const rows = { baseline: [], filter: [] };
for (let r = 0; r < repeats; r++) {
  rows.baseline.push(cpu(baseline) / t.length);
  rows.filter.push(cpu(filtered) / t.length);
}
console.log(JSON.stringify({ ...rows, sink }));
"""

CPP_BENCH = r"""
#include <pepnet_client/filter.hpp>
#include <time.h>
#include <cstdio>
#include <fstream>
#include <vector>
static double cpu_us() {
  timespec s;
  clock_gettime(CLOCK_THREAD_CPUTIME_ID, &s);
  return s.tv_sec * 1e6 + s.tv_nsec / 1e3;
}
int main(int argc, char** argv) {
  std::ifstream in(argv[1], std::ios::binary);
  long n; int repeats = std::atoi(argv[2]);
  in.read(reinterpret_cast<char*>(&n), sizeof n);
  std::vector<int64_t> t(n); std::vector<pepnet::Vec3> x(n); std::vector<pepnet::Quat> q(n);
  in.read(reinterpret_cast<char*>(t.data()), n * 8);
  in.read(reinterpret_cast<char*>(x.data()), n * 24);
  in.read(reinterpret_cast<char*>(q.data()), n * 32);
  volatile double sink = 0;
  std::printf("{\"baseline\": [");
  std::vector<double> base, filt;
  for (int r = 0; r < repeats + 1; ++r) {  // the first round warms the caches
    double a = cpu_us();
    for (long i = 0; i < n; ++i) sink = sink + x[i][0] + q[i][3];
    double b = cpu_us();
    pepnet::PoseFilter f;
    for (long i = 0; i < n; ++i) {
      auto out = f.update(t[i], x[i], q[i]);
      sink = sink + out.first[0] + out.second[3];
    }
    double c = cpu_us();
    if (r) { base.push_back((b - a) / n); filt.push_back((c - b) / n); }
  }
  for (std::size_t i = 0; i < base.size(); ++i) std::printf("%s%.6f", i ? ", " : "", base[i]);
  std::printf("], \"filter\": [");
  for (std::size_t i = 0; i < filt.size(); ++i) std::printf("%s%.6f", i ? ", " : "", filt[i]);
  std::printf("]}\n");
}
"""


def stream(count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A noisy path: t [T] us, translation [T, 3], quaternion [T, 4]."""
    rng = np.random.default_rng(0)
    t = np.arange(count, dtype=np.int64) * DT_US
    s = t * 1e-6
    x = np.stack([np.sin(s), np.cos(0.7 * s), 0.2 * s], axis=1) + rng.normal(0.0, 0.009, (count, 3))
    rotvecs = np.outer(s, [0.3, 1.5, -0.6]) + rng.normal(0.0, 0.0116, (count, 3))
    q = np.array([reference._exp(r) for r in rotvecs])
    return t, x, q


def cpu_per_pose(fn, count: int) -> float:
    start = time.process_time()
    fn()
    return (time.process_time() - start) / count * 1e6


Rows = dict[str, dict[str, list[float]]]  # name: {"baseline": [us per pose], "filter": [...]}


def python_rows(t: np.ndarray, x: np.ndarray, q: np.ndarray, repeats: int) -> Rows:
    ts, xs, qs = t.tolist(), [tuple(v) for v in x.tolist()], [tuple(v) for v in q.tolist()]
    poses = [Pose(i, ts[i], xs[i], qs[i], (0.0, 0.0, 0.0), 0, 0, 1) for i in range(len(ts))]
    xa, qa = list(x), list(q)  # numpy rows, as the server's reference filter gets them
    sink = []

    def baseline() -> None:
        for i in range(len(ts)):
            sink.append((xs[i], qs[i]))
        sink.clear()

    def sdk() -> None:
        f = PoseFilter()
        for i in range(len(ts)):
            sink.append(f.update(ts[i], xs[i], qs[i]))
        sink.clear()

    def sdk_apply() -> None:
        f = PoseFilter()
        for p in poses:
            sink.append(f.apply(p))
        sink.clear()

    def numpy_reference() -> None:
        f = reference.PoseFilter()
        for i in range(len(ts)):
            sink.append(f.update(ts[i], xa[i], qa[i]))
        sink.clear()

    measures = {"baseline": baseline, "sdk": sdk, "sdk_apply": sdk_apply, "reference": numpy_reference}
    rows: dict[str, list[float]] = {k: [] for k in measures}
    for _ in range(repeats):  # interleaved: every measure once per repeat
        for name, fn in measures.items():
            rows[name].append(cpu_per_pose(fn, len(ts)))
    base = rows.pop("baseline")
    return {
        "Python SDK update": {"baseline": base, "filter": rows["sdk"]},
        "Python SDK apply(Pose)": {"baseline": base, "filter": rows["sdk_apply"]},
        "Python reference (server)": {"baseline": base, "filter": rows["reference"]},
    }


def node_rows(t: np.ndarray, x: np.ndarray, q: np.ndarray, repeats: int, tmp: Path) -> Rows | None:
    node = shutil.which("node")
    if node is None or not TS_SDK.is_file():
        print("TypeScript: skipped (node or the built SDK is missing: make clients-setup)")
        return None
    poses = tmp / "poses.json"
    poses.write_text(json.dumps([t.tolist(), x.tolist(), q.tolist()]))
    env = {**os.environ, "SDK": str(TS_SDK), "POSES": str(poses), "REPEATS": str(repeats)}
    out = json.loads(
        subprocess.run([node, "-e", NODE_BENCH], env=env, capture_output=True, text=True, check=True).stdout
    )
    return {"TypeScript SDK update": {"baseline": out["baseline"], "filter": out["filter"]}}


def cpp_rows(t: np.ndarray, x: np.ndarray, q: np.ndarray, repeats: int, tmp: Path) -> Rows | None:
    cxx = shutil.which("g++")
    if cxx is None:
        print("C++: skipped (no g++)")
        return None
    source, binary, data = tmp / "bench.cpp", tmp / "bench", tmp / "poses.bin"
    source.write_text(CPP_BENCH)
    include = ROOT / "clients" / "cpp" / "include"
    subprocess.run([cxx, "-O2", "-std=c++17", f"-I{include}", str(source), "-o", str(binary)], check=True)
    with data.open("wb") as f:
        f.write(np.int64(len(t)).tobytes())
        for a, dtype in ((t, "<i8"), (x, "<f8"), (q, "<f8")):
            f.write(np.ascontiguousarray(a, dtype=dtype).tobytes())
    out = json.loads(
        subprocess.run(
            [str(binary), str(data), str(repeats)], capture_output=True, text=True, check=True
        ).stdout
    )
    return {"C++ SDK update": out}


def lag_ms(speed: float) -> tuple[float, float]:
    """The reference filter's steady delay (ms) behind a noiseless ramp at `speed` m/s and rad/s."""
    n = 2000
    t = np.arange(n, dtype=np.int64) * DT_US
    s = t * 1e-6
    x = np.zeros((n, 3))
    x[:, 0] = speed * s
    q = np.array([reference._exp(np.array([0.0, 0.0, speed * si])) for si in s])
    fx, fq = reference.smooth(t, x, q)
    behind_m = x[-1, 0] - fx[-1, 0]
    behind_rad = 2.0 * math.acos(min(1.0, abs(float(fq[-1] @ q[-1]))))
    return behind_m / speed * 1e3, behind_rad / speed * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--poses", type=int, default=20_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    t, x, q = stream(args.poses)
    rows = python_rows(t, x, q, args.repeats)
    with tempfile.TemporaryDirectory() as tmp:
        for more in (node_rows(t, x, q, args.repeats, Path(tmp)), cpp_rows(t, x, q, args.repeats, Path(tmp))):
            rows.update(more or {})
    print(f"{args.poses} poses, {args.repeats} repeats interleaved, load average {os.getloadavg()[0]:.1f}")
    print(f"{'us per pose (CPU, median)':28} {'baseline':>9} {'filter':>9} {'added':>9} {'ratio':>7}")
    for name, r in rows.items():
        base, filt = statistics.median(r["baseline"]), statistics.median(r["filter"])
        print(f"{name:28} {base:9.3f} {filt:9.3f} {filt - base:9.3f} {filt / base:6.1f}x")
    print("\nlag behind a ramp (the filter's delay, ms): speed, translation (m/s), rotation (rad/s)")
    for speed in (0.1, 0.5, 1.0, 2.0):
        lag_t, lag_r = lag_ms(speed)
        print(f"  {speed:4.1f}  {lag_t:6.2f}  {lag_r:6.2f}")


if __name__ == "__main__":
    main()
