// The TypeScript SDK's rows of bench/bench_windowing.py, which writes the stream and runs this:
//   node bench/bench_windowing.cjs EVENTS CHUNK REPEATS N
// with PEPNET_BENCH_DIR (t.f64, x.bin, y.bin, p.bin: the stream's columns; expected.f32: the
// reference's points of the first 3 windows) and PEPNET_BENCH_SDK (the built SDK's index.js).
// Prints one JSON object of rows: events/s from this process's CPU time, median of REPEATS.
"use strict";
const fs = require("node:fs");
const path = require("node:path");
const { Windower, relativePoints, encodeWindow } = require(process.env.PEPNET_BENCH_SDK);

const [total, chunk, repeats, n] = process.argv.slice(2).map(Number);
const dir = process.env.PEPNET_BENCH_DIR;
const read = (name, C) => {
  const b = fs.readFileSync(path.join(dir, name));
  return new C(b.buffer.slice(b.byteOffset, b.byteOffset + b.byteLength));
};
const ev = { t: read("t.f64", Float64Array), x: read("x.bin", Uint16Array), y: read("y.bin", Uint16Array), p: read("p.bin", Uint8Array) };
const chunks = [];
for (let a = 0; a < total; a += chunk) {
  const b = Math.min(a + chunk, total);
  chunks.push({ t: ev.t.subarray(a, b), x: ev.x.subarray(a, b), y: ev.y.subarray(a, b), p: ev.p.subarray(a, b) });
}

const expected = read("expected.f32", Float32Array); // the reference's points of windows 0, 1, 2
const first = new Windower(n).push(chunks[0]).slice(0, 3);
const got = Float32Array.from(first.flatMap((w) => Array.from(relativePoints(w, n))));
if (got.length !== expected.length || got.some((v, i) => v !== expected[i])) throw new Error("TypeScript SDK: windows 0-2 differ from pepnet.events");

function cpu(fn) {
  const start = process.cpuUsage();
  fn();
  const d = process.cpuUsage(start);
  return (d.user + d.system) / 1e6;
}

let sink = 0; // keeps the results alive, so no work is optimised away
const push = (sample) => () => {
  const w = new Windower(n);
  for (const c of chunks) for (const window of w.push(c)) sink += sample ? relativePoints(window, n)[0] : window.t.length;
};
const copy = () => {
  for (const c of chunks) sink += c.t.slice().length + c.x.slice().length + c.y.slice().length + c.p.slice().length;
};
const head = (k) => ev[k].subarray(0, 500 * (n + 1));
const some = new Windower(n).push({ t: head("t"), x: head("x"), y: head("y"), p: head("p") }); // per-window timings
const each = (fn) => () => { for (const w of some) sink += fn(w); };

const runs = { sdk: [], push: [], copy: [], points: [], encode: [] };
for (let r = 0; r < repeats; r++) {
  runs.sdk.push(cpu(push(true)));
  runs.push.push(cpu(push(false)));
  runs.copy.push(cpu(copy));
  runs.points.push(cpu(each((w) => relativePoints(w, n)[1])));
  runs.encode.push(cpu(each((w) => encodeWindow(w).t.length)));
}
const median = (v) => [...v].sort((a, b) => a - b)[Math.floor(v.length / 2)];
const m = Object.fromEntries(Object.entries(runs).map(([k, v]) => [k, median(v)]));
const per = 1e6 / some.length;
process.stdout.write(JSON.stringify({
  "TypeScript SDK": { sampled: total / m.sdk, push: total / m.push, points_us: m.points * per, encode_us: m.encode * per },
  "copy (Node)": { sampled: total / m.copy, push: total / m.copy },
}));
process.stderr.write(`checksum ${sink}\n`);
