// The windower, the sampling rule and encodeWindow against the shared vectors of clients/vectors,
// which clients/vectors/generate.py makes from the reference rule (pepnet.events).
import { test } from "node:test";
import * as assert from "node:assert/strict";
import { readFileSync } from "node:fs";
import * as path from "node:path";
import { Windower, encodeWindow, makeWindow, micros, readEvents, tumLine, relativePoints, sampleIndices, timestampUs, type EventChunk } from "../src";
import { type Case, VECTORS, pushInChunks } from "./support";

const load = (name: string) => JSON.parse(readFileSync(path.join(VECTORS, name), "utf8")).cases;

const hex = (a: Uint8Array) => Buffer.from(a).toString("hex");

for (const c of load("windows.json") as Case[]) {
  test(`windower matches the vectors: ${c.name}`, () => {
    for (const chunk of [...c.chunks, ...c.schedules]) {
      const windower = new Windower(c.n, c.first_seq);
      const windows = pushInChunks(windower, c.events, chunk);
      assert.equal(windows.length, c.windows.length, `chunks of ${chunk}`);
      assert.equal(windower.pending, c.tail);
      windows.forEach((got, i) => {
        const want = c.windows[i];
        assert.equal(got.seq, want.seq);
        assert.deepEqual(Array.from(got.t), c.events.t.slice(want.start, want.stop));
        assert.equal(timestampUs(got), want.timestamp_us);
        const e = encodeWindow(got);
        assert.equal(e.num_events, want.stop - want.start);
        assert.deepEqual({ t: hex(e.t), x: hex(e.x), y: hex(e.y), p: hex(e.p) }, want.encoded_hex);
        assert.deepEqual(Array.from(relativePoints(got, c.n)), want.relative_points.flat());
      });
    }
  });
}

test("sampling matches the vectors", () => {
  for (const c of load("sampling.json") as { m: number; n: number; indices: number[] }[]) {
    assert.deepEqual(sampleIndices(c.m, c.n), c.indices, `m = ${c.m}, n = ${c.n}`);
  }
});

for (const c of load("refusals.json") as { name: string; n: number; chunks: any[]; error: string }[]) {
  test(`windower refuses what the vectors refuse: ${c.name}`, () => {
    const w = new Windower(c.n);
    const chunks = [...c.chunks];
    const refused = chunks.pop();
    for (const chunk of chunks) w.push(chunk);
    assert.throws(() => w.push(refused), { name: "RangeError", message: c.error });
  });
}

test("windower refuses bad chunks with the field and the rule", () => {
  const w = new Windower(4);
  assert.throws(() => w.push({ t: [1, 2, 3], x: [0, 0], y: [0, 0, 0] }), {
    message: "events: t, x, y (and p) need the same length, got t 3, x 2, y 3",
  });
  assert.throws(() => w.push({ t: [0.5], x: [0], y: [0] }), /^RangeError: t: must hold integers .* got 0.5 at index 0$/);
  assert.throws(() => w.push({ t: [1], x: [70000], y: [0] }), { message: "x: must hold integers in [0, 65535], got 70000 at index 0" });
  w.push({ t: [1, 2], x: [0, 0], y: [0, 0], p: [1, 0] });
  assert.throws(() => w.push({ t: [3], x: [0], y: [0] }), /^RangeError: p: this stream's first chunk came with polarities/);
  assert.throws(() => new Windower(0), { message: "n: must be a positive integer, got 0" });
});

test("micros: the reader's exact microseconds, as the vectors give them", () => {
  for (const c of load("reader.json") as { text: string; us: number }[]) assert.equal(micros(c.text), c.us, c.text);
  assert.throws(() => micros("abc"), { message: 'not a number of seconds: "abc"' });
});

test("readEvents reads a fixture file in chunks with the reference's timestamps", async () => {
  const file = path.join(VECTORS, "..", "..", "tests", "fixtures", "ijrr", "shapes_rotation", "events.txt");
  const c = (load("windows.json") as Case[]).find((c) => c.name === "ijrr-1024")!;
  const chunks: EventChunk[] = [];
  for await (const chunk of readEvents(file, 1000)) chunks.push(chunk);
  assert.ok(chunks.every((ch) => ch.t.length <= 1000));
  const t = chunks.flatMap((ch) => ch.t);
  assert.deepEqual(t.slice(0, c.events.t.length), c.events.t);
  assert.deepEqual(chunks.flatMap((ch) => ch.x).slice(0, c.events.x.length), c.events.x);
});

test("tumLine writes seconds exactly from the microseconds", () => {
  const pose = { seq: 0, timestampUs: 43_000_029, translation: [1, 2, 3.5], quaternion: [0, 0, 0, 1], euler: [0, 0, 0], computeUs: 0, queueUs: 0, batchSize: 1 } as const;
  assert.equal(tumLine({ ...pose, translation: [1, 2, 3.5], quaternion: [0, 0, 0, 1], euler: [0, 0, 0] }), "43.000029 1 2 3.5 0 0 0 1");
});

const ijrr = () => (load("windows.json") as Case[]).find((c) => c.name === "ijrr-1024")!.events;

test("windows keep their events when the caller refills its buffers (a driver's reused arrays)", () => {
  const ev = ijrr();
  const n = 8, chunk = 5;
  const buf = { t: new Float64Array(chunk), x: new Uint16Array(chunk), y: new Uint16Array(chunk), p: new Uint8Array(chunk) };
  const windower = new Windower(n);
  const windows = [];
  for (let a = 0; a < 50; a += chunk) {
    for (const k of ["t", "x", "y", "p"] as const) buf[k].set(ev[k]!.slice(a, a + chunk));
    windows.push(...windower.push(buf));
  }
  for (const k of ["t", "x", "y", "p"] as const) buf[k].fill(0);
  assert.equal(windows.length, 5);
  assert.equal(windower.pending, 50 - 5 * (n + 1));
  windows.forEach((w, i) => {
    const [a, b] = [i * (n + 1), (i + 1) * (n + 1)]; // each spans two chunks: the tail, then the next chunk
    assert.deepEqual(Array.from(w.t), ev.t.slice(a, b));
    assert.deepEqual(Array.from(w.x), ev.x.slice(a, b));
    assert.deepEqual(Array.from(w.p!), ev.p!.slice(a, b));
  });
});

test("relativePoints of any window length: floor(i * M / N), the indices kept per (M, N) in turn", () => {
  const ev = ijrr();
  for (let round = 0; round < 2; round++) {
    for (const [m, n] of [[1025, 1024], [3000, 1024], [1025, 1024], [2000, 7], [9, 8], [1, 1]]) {
      const w = makeWindow({ t: ev.t.slice(0, m), x: ev.x.slice(0, m), y: ev.y.slice(0, m) });
      const idx = sampleIndices(m, n); // held to the vectors above
      const want = idx.flatMap((k) => [w.x[k], w.y[k], Math.fround(w.t[k] - w.t[idx[0]])]);
      const got = relativePoints(w, n);
      assert.deepEqual(Array.from(got), want, `m = ${m}, n = ${n}`);
      got.fill(-1); // the caller's to change: the next call is unaffected
      assert.deepEqual(Array.from(relativePoints(w, n)), want);
    }
  }
});

test("encodeWindow writes t as int64 little-endian exactly, negative and at +-(2^53 - 1) too", () => {
  const t = [-(2 ** 53 - 1), -(2 ** 32) - 1, -(2 ** 32), -1, 0, 1, 2 ** 31, 2 ** 32 - 1, 2 ** 32, 2 ** 53 - 1];
  const e = encodeWindow(makeWindow({ t, x: t.map((_, i) => 65535 - i), y: t.map((_, i) => i) }));
  const want = new DataView(new ArrayBuffer(8 * t.length));
  t.forEach((v, i) => want.setBigInt64(8 * i, BigInt(v), true));
  assert.equal(hex(e.t), hex(new Uint8Array(want.buffer)));
  assert.equal(hex(e.x), Buffer.from(Uint16Array.from(t, (_, i) => 65535 - i).buffer).toString("hex"));
  assert.equal(e.p.length, 0);
});

test("every array type gives the same windows; values outside a field's range are refused in any type", () => {
  const ev = ijrr();
  const bytes = (ws: ReturnType<Windower["push"]>) => ws.map((w) => Object.values(encodeWindow(w)).map(String).join());
  const want = bytes(new Windower(16).push(ev));
  const typed = { t: Float64Array.from(ev.t), x: Int32Array.from(ev.x), y: Uint16Array.from(ev.y), p: Uint8Array.from(ev.p!) };
  assert.deepEqual(bytes(new Windower(16).push(typed)), want);
  const other = { t: ev.t, x: Uint32Array.from(ev.x), y: Float32Array.from(ev.y), p: Uint16Array.from(ev.p!) };
  assert.deepEqual(bytes(new Windower(16).push(other)), want);
  assert.throws(() => new Windower(4).push({ t: [1, 2], x: Int32Array.of(0, -1), y: [0, 0] }), {
    message: "x: must hold integers in [0, 65535], got -1 at index 1",
  });
  assert.throws(() => new Windower(4).push({ t: [1, 2], x: [0, 0], y: Uint32Array.of(0, 70000) }), {
    message: "y: must hold integers in [0, 65535], got 70000 at index 1",
  });
  assert.throws(() => new Windower(4).push({ t: Float64Array.of(1, 2.5), x: [0, 0], y: [0, 0] }), /^RangeError: t: must hold integers .* got 2.5 at index 1$/);
});
