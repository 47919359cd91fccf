// Cutting the device's event stream into windows: the rule of pepnet.events.cut_windows.
//
// Windows are consecutive and do not overlap; a window closes at the first
// event that makes it hold more than N events, so each holds N + 1 events (the
// server samples it to N and answers with the pose at its last event). Events
// arrive in chunks of any size; the incomplete tail (at most N events) waits
// for the next chunk. The shared vectors in clients/vectors hold this file to
// the reference rule.
//
// t is a JS number of integer microseconds (exact up to 2^53 us, about 285
// years), kept in a Float64Array: arithmetic and JSON stay plain numbers, and
// encodeWindow writes it as int64 little-endian.

/** A chunk of events, or a window: one element per event in every array. */
export interface Events {
  t: ArrayLike<number>; // integer microseconds, non-decreasing
  x: ArrayLike<number>; // pixel column, 0..65535 (the server checks the sensor width)
  y: ArrayLike<number>; // pixel row
  p?: ArrayLike<number>; // polarity 0/1, optional (the model does not use it)
}

export interface Window {
  t: Float64Array;
  x: Uint16Array;
  y: Uint16Array;
  p?: Uint8Array;
  seq: number; // the window's number in the stream, echoed in its pose
}

/** The last event's time: the pose the server answers is the pose at it. */
export function timestampUs(w: Window): number {
  return w.t[w.t.length - 1];
}

/** Streaming windows of n + 1 events: push chunks of any size, get the windows they complete. */
export class Windower {
  readonly n: number;
  readonly size: number;
  nextSeq: number;
  private tail: Window | undefined; // undefined until the first push fixes whether p is sent

  constructor(n: number, firstSeq = 0) {
    if (!Number.isInteger(n) || n <= 0) throw new RangeError(`n: must be a positive integer, got ${n}`);
    this.n = n;
    this.size = n + 1;
    this.nextSeq = firstSeq;
  }

  /** Events waiting in the incomplete tail (0..n). */
  get pending(): number {
    return this.tail ? this.tail.t.length : 0;
  }

  /** Append a chunk of events (in time order); return the windows it completes, oldest first. */
  push(chunk: Events): Window[] {
    check(chunk);
    const tail = this.tail;
    if (tail && (chunk.p === undefined) !== (tail.p === undefined)) {
      const sent = tail.p ? "with" : "without";
      throw new RangeError(`p: this stream's first chunk came ${sent} polarities; every chunk must do the same`);
    }
    // One copy of every event (the tail, then the chunk, converted on the way): the windows are
    // views of it, never of the caller's arrays, which a driver may reuse.
    const all: Window = {
      t: joined(Float64Array, chunk.t, tail?.t),
      x: joined(Uint16Array, chunk.x, tail?.x),
      y: joined(Uint16Array, chunk.y, tail?.y),
      p: chunk.p && joined(Uint8Array, chunk.p, tail?.p),
      seq: 0,
    };
    const count = Math.floor(all.t.length / this.size); // = cut_windows(len(t), n).length
    const windows: Window[] = new Array(count);
    for (let i = 0; i < count; i++) windows[i] = view(all, i * this.size, (i + 1) * this.size, this.nextSeq++);
    this.tail = view(all, count * this.size, all.t.length, 0);
    return windows;
  }
}

/** A window from arrays of your own, checked like the windower's input (copied: the window owns them). */
export function makeWindow(events: Events, seq = 0): Window {
  check(events);
  const { t, x, y, p } = events;
  return { t: joined(Float64Array, t), x: joined(Uint16Array, x), y: joined(Uint16Array, y), p: p && joined(Uint8Array, p), seq };
}

/** floor(i * m / n), i = 0..n-1: the events kept when a window of m >= n events is sampled to n. */
export function sampleIndices(m: number, n: number): number[] {
  return Array.from(sampling(m, n));
}

/** The model's input for a window: float32 [n, 3] of (x px, y px, t us since the first event), row-major. */
export function relativePoints(w: Window, n: number): Float32Array {
  const idx = sampling(w.t.length, n);
  const { t, x, y } = w;
  const out = new Float32Array(n * 3);
  const t0 = t[idx[0]];
  for (let i = 0, o = 0; i < n; i++, o += 3) {
    const k = idx[i];
    out[o] = x[k];
    out[o + 1] = y[k];
    out[o + 2] = t[k] - t0; // exact in float64 (|t| < 2^53), then one rounding to float32, as numpy does
  }
  return out;
}

// The indices of the last (m, n) sampled: they depend on nothing else, and a stream's windows all
// have m = N + 1.
let lastSampling = { m: 0, n: 0, idx: new Uint32Array(0) };

function sampling(m: number, n: number): Uint32Array {
  if (!(n > 0 && n <= m)) throw new RangeError(`n: must be in [1, ${m}] for a window of ${m} events, got ${n}`);
  if (lastSampling.m !== m || lastSampling.n !== n) {
    const idx = new Uint32Array(n);
    // i * m stays far below 2^53 for any window the server takes, so this is exact integer arithmetic.
    for (let i = 0; i < n; i++) idx[i] = Math.floor((i * m) / n);
    lastSampling = { m, n, idx };
  }
  return lastSampling.idx;
}

type Column = Float64Array | Uint16Array | Uint8Array;

/** The values after those held, in a new array of the column's type (set converts them; check has
 * held them to the type's range, so the conversion is exact). */
function joined<A extends Column>(C: { new (n: number): A }, values: ArrayLike<number>, held?: A): A {
  const before = held ? held.length : 0;
  const out = new C(before + values.length);
  if (held) out.set(held);
  out.set(values, before);
  return out;
}

function view(w: Window, a: number, b: number, seq: number): Window {
  return { t: w.t.subarray(a, b), x: w.x.subarray(a, b), y: w.y.subarray(a, b), p: w.p?.subarray(a, b), seq };
}

// The input rules of every SDK (docs/CLIENTS.md, clients/vectors/refusals.json): integer values in
// these ranges; t stops at 2^53 - 1 us (285 years), where JavaScript's numbers stop being exact.
function checked(name: string, values: ArrayLike<number>, min: number, max: number): void {
  const range = INTEGER_ARRAYS.find(([C]) => values instanceof C);
  if (range && range[1] >= min && range[2] <= max) return; // the array's type holds only such values
  for (let i = 0; i < values.length; i++) {
    const v = values[i];
    if (!Number.isInteger(v) || v < min || v > max) {
      throw new RangeError(`${name}: must hold integers in [${min}, ${max}], got ${v} at index ${i}`);
    }
  }
}

const INTEGER_ARRAYS: [{ new (n: number): ArrayLike<number> }, number, number][] = [
  [Uint8Array, 0, 0xff],
  [Uint8ClampedArray, 0, 0xff],
  [Uint16Array, 0, 0xffff],
  [Int8Array, -0x80, 0x7f],
  [Int16Array, -0x8000, 0x7fff],
  [Int32Array, -0x80000000, 0x7fffffff],
  [Uint32Array, 0, 0xffffffff],
];

function check(e: Events): void {
  checked("t", e.t, Number.MIN_SAFE_INTEGER, Number.MAX_SAFE_INTEGER);
  checked("x", e.x, 0, 0xffff);
  checked("y", e.y, 0, 0xffff);
  if (e.p !== undefined) checked("p", e.p, 0, 0xff);
  const lengths: [string, number][] = [["t", e.t.length], ["x", e.x.length], ["y", e.y.length]];
  if (e.p) lengths.push(["p", e.p.length]);
  if (lengths.some(([, l]) => l !== e.t.length)) {
    const got = lengths.map(([k, l]) => `${k} ${l}`).join(", ");
    throw new RangeError(`events: t, x, y (and p) need the same length, got ${got}`);
  }
}
